//! Camera frames are device data: blob detection, correspondence and PnP must not panic on any
//! pixels. The input is a small frame (its first byte picks the width) scaled into a
//! 2560×2048-camera's corner, and every blob found goes through correspondence and PnP.
#![no_main]

use agvloc_fusion::blobs::{detect, DetectorConfig, Image};
use agvloc_fusion::camera::Camera;
use agvloc_fusion::target::Target;
use agvloc_fusion::vision::{correspond, VisionConfig};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((&w, pixels)) = data.split_first() else { return };
    let w = usize::from(w).max(1);
    let h = pixels.len() / w;
    let Ok(img) = Image::new(w, h, &pixels[..w * h]) else { return };
    let blobs = detect(&img, &DetectorConfig::default());
    let _ = correspond(&Camera::default(), &Target::default(), &blobs, None, &VisionConfig::default());
});
