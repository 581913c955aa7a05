//! A bag upload: arbitrary bytes as a bare .mcap, opened, listed and read to the end, and its
//! index read as cutting it into parts reads it (message indexes, chunk ranges).
#![no_main]

use std::collections::HashSet;

use libfuzzer_sys::fuzz_target;
use lidarlabel_worker::{Bag, BagError};

fuzz_target!(|data: &[u8]| {
    let dir = tempfile::tempdir().expect("temp dir");
    let path = dir.path().join("fuzz.mcap");
    std::fs::write(&path, data).expect("write input");
    let Ok(bag) = Bag::open(&path) else { return };
    let _ = bag.time_range();
    let Ok(topics) = bag.topics() else { return };
    let names: HashSet<String> = topics.into_iter().map(|t| t.name).collect();
    for t in &names {
        let _ = bag.indexed_log_times(t);
        let _ = bag.first_message_bound(t);
    }
    let _ = lidarlabel_worker::mcap_split_records(&path);
    let _ = lidarlabel_worker::mcap_window_records(&path, 0, u64::MAX);
    let mut bytes = 0usize;
    let _ = bag.read::<BagError>(&names, |m| {
        bytes += m.data.len() + m.topic.len() + m.type_name.len();
        Ok(())
    });
    std::hint::black_box(bytes);
});
