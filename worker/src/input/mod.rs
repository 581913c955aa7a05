//! What comes in: bags (MCAP, rosbag2 SQLite3, ROS 1; uploaded archives of them), their CDR
//! messages, and the point clouds and images in them. Nothing here knows what a run labels.

pub mod archive;
pub mod bag;
pub mod cloud;
pub mod db3;
pub mod image;
pub mod msgs;
pub mod ros1;
pub mod wire;
