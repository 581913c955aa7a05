//! A bag upload: arbitrary bytes as a bare .mcap, opened, listed and read to the end.
#![no_main]

use std::collections::HashSet;

use libfuzzer_sys::fuzz_target;
use lidarlabel_worker::bag::{Bag, BagError};

fuzz_target!(|data: &[u8]| {
    let dir = tempfile::tempdir().expect("temp dir");
    let path = dir.path().join("fuzz.mcap");
    std::fs::write(&path, data).expect("write input");
    let Ok(bag) = Bag::open(&path) else { return };
    let _ = bag.time_range();
    let Ok(topics) = bag.topics() else { return };
    let names: HashSet<String> = topics.into_iter().map(|t| t.name).collect();
    let mut bytes = 0usize;
    let _ = bag.read::<BagError>(&names, |m| {
        bytes += m.data.len() + m.topic.len() + m.type_name.len();
        Ok(())
    });
    std::hint::black_box(bytes);
});
