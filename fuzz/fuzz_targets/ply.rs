//! Any bytes given to the PLY reader give a point cloud or an error, and
//! rasterizing a cloud that was read never panics.
#![no_main]
use libfuzzer_sys::fuzz_target;
use marsloc_core::io::ply::{PointFilter, rasterize, read_points};

fuzz_target!(|data: &[u8]| {
    if let Ok(cloud) = read_points(data) {
        let _ = rasterize(&cloud, 1.0, None, 1 << 20);
        let _ = rasterize(&cloud, 0.37, Some(&PointFilter::ground()), 1 << 20);
    }
});
