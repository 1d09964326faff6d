//! Camera frames are device data: blob detection, correspondence and PnP must not panic on any
//! pixels. The input is a small frame (its first byte picks the width) scaled into a
//! 2560×2048-camera's corner, and every blob found goes through correspondence and PnP.
#![no_main]

use agvloc_fusion::blobs::{detect, DetectorConfig, Image};
use agvloc_fusion::camera::Camera;
use agvloc_fusion::target::{Target, TargetSet};
use agvloc_fusion::vision::{correspond, correspond_set, VisionConfig};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((&w, pixels)) = data.split_first() else { return };
    let w = usize::from(w).max(1);
    let h = pixels.len() / w;
    let Ok(img) = Image::new(w, h, &pixels[..w * h]) else { return };
    let blobs = detect(&img, &DetectorConfig::default());
    let _ = correspond(&Camera::default(), &Target::default(), &blobs, None, &VisionConfig::default());
    // A set of two (the reference and a copy 3 m aside), lost and tracking on either.
    let t = Target::default();
    let Ok(far) = t.placed("T2", 0.0, nalgebra::Vector3::new(0.0, 3.0, 0.0)) else { return };
    let Ok(set) = TargetSet::new(vec![(1, t), (2, far)]) else { return };
    let camera = Camera::default();
    let _ = correspond_set(&camera, &set, &blobs, None, &VisionConfig::default());
    let pose = agvloc_fusion::distinguish::view_of(set.targets().last().unwrap_or(&Target::default()), 6.0, 0.2, true, 0.0);
    let _ = correspond_set(&camera, &set, &blobs, Some((1, &pose)), &VisionConfig::default());
});
