//! A PointCloud2 message: CDR → msgs::decode → cloud::decode_cloud.
#![no_main]

use libfuzzer_sys::fuzz_target;
use lidarlabel_worker::{
    decode_cloud, msgs,
    msgs::{types, PointCloud2},
};

fuzz_target!(|data: &[u8]| {
    let Ok(msg) = msgs::decode::<PointCloud2>(types::POINT_CLOUD2, data) else {
        return;
    };
    if let Ok(cloud) = decode_cloud(&msg) {
        // Every point of the message, in order, and nothing else.
        assert_eq!(cloud.xyz.len(), cloud.intensity.len());
        assert_eq!(cloud.len() as u64, msg.width as u64 * msg.height as u64);
    }
});
