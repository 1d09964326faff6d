//! Criterion benchmarks of the vision hot paths on a synthetic 2560×2048 frame of the reference
//! target at 6 m (Gaussian spots at the projected LEDs on a dark background):
//! `cargo bench -p agvloc-fusion` (pin with `taskset -c 1`).

// A benchmark may panic on bad setup: that is how it fails.
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

use agvloc_fusion::blobs::{detect, detect_in, DetectorConfig, Image, Window};
use agvloc_fusion::camera::Camera;
use agvloc_fusion::pnp::{solve_pnp, Pose};
use agvloc_fusion::target::Target;
use agvloc_fusion::vision::{correspond, VisionConfig};
use criterion::{criterion_group, criterion_main, Criterion};
use nalgebra::{Vector2, Vector3};
use std::hint::black_box;

fn frame(camera: &Camera, target: &Target, pose: &Pose) -> Vec<u8> {
    let (w, h) = (camera.width as usize, camera.height as usize);
    let mut img = vec![4u8; w * h];
    for l in &target.leds {
        let p = camera.project(&pose.to_camera(&l.position_m)).unwrap();
        let (x0, y0) = (p[0] as usize - 8, p[1] as usize - 8);
        for y in y0..y0 + 17 {
            for x in x0..x0 + 17 {
                let d2 = (x as f64 - p[0]).powi(2) + (y as f64 - p[1]).powi(2);
                let v = 4.0 + 226.0 * (-d2 / (2.0 * 1.8 * 1.8)).exp();
                img[y * w + x] = v.round() as u8;
            }
        }
    }
    img
}

fn benches(c: &mut Criterion) {
    let camera = Camera::default();
    let target = Target::default();
    let pose = Pose::looking(
        Vector3::new(6.0, 1.0, 0.1),
        (-1.0f64).atan2(-6.0),
        0.0,
        0.05,
    );
    let pixels = frame(&camera, &target, &pose);
    let img = Image::new(camera.width as usize, camera.height as usize, &pixels).unwrap();
    let config = VisionConfig::default();
    let det = DetectorConfig::default();
    let blobs = detect(&img, &det);
    assert_eq!(blobs.len(), 16, "{blobs:?}");
    let windows: Vec<Window> = blobs
        .iter()
        .filter_map(|b| Window::around(b.centre, 12.0, img.width, img.height))
        .collect();
    let m = correspond(&camera, &target, &blobs, Some(&pose), &config).unwrap();
    let world: Vec<Vector3<f64>> = m
        .pairs
        .iter()
        .map(|&(i, _)| target.leds[i].position_m)
        .collect();
    let px: Vec<Vector2<f64>> = m.pairs.iter().map(|&(_, j)| blobs[j].centre).collect();
    c.bench_function("detect_full_frame", |b| {
        b.iter(|| detect(black_box(&img), &det))
    });
    c.bench_function("detect_roi", |b| {
        b.iter(|| detect_in(black_box(&img), &windows, &det))
    });
    c.bench_function("correspond_tracking", |b| {
        b.iter(|| correspond(&camera, &target, black_box(&blobs), Some(&pose), &config))
    });
    c.bench_function("solve_pnp_16", |b| {
        b.iter(|| solve_pnp(&camera, black_box(&world), black_box(&px)))
    });
}

criterion_group!(vision, benches);
criterion_main!(vision);
