//! A job config: the pipeline's Config::from_json (with validate) and the service's check
//! (`job_config`: JSON Schema, then the same Config).
#![no_main]

use libfuzzer_sys::fuzz_target;
use lidarlabel_worker::Config;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let direct = Config::from_json(text);
    if let Ok(value) = serde_json::from_str::<serde_json::Value>(text) {
        let checked = lidarlabel_worker::job_config::check(&value);
        // What the API accepts the pipeline accepts too.
        if let Ok(cfg) = checked {
            assert!(cfg.validate().is_ok());
            if let Ok(d) = direct {
                assert_eq!(d, cfg, "{text}");
            }
        }
    }
});
