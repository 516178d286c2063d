//! Keyframe selection on the synthetic drive: it keeps frames while the rig
//! moves and turns, and none while it stands still.

use omnisplat::gpu::Compute;
use omnisplat::kernels::erp_cubemap::Filter;
use omnisplat::pipeline::{self, RunOptions};
use omnisplat::stages::keyframes::{KeyframeMethod, KeyframeParams};
use omnisplat::synth::{self, SynthParams};

fn keyframes_of(method: KeyframeMethod) -> Vec<u32> {
    let tmp = tempfile::tempdir().unwrap();
    let log = tmp.path().join("log");
    let mut p = SynthParams {
        frames: 40,
        erp_width: 512,
        seed: 2,
        gt_samples_per_m2: 0.1,
        ..Default::default()
    };
    p.lidar.azimuth_steps = 600;
    synth::run(&p, &log).unwrap();
    let out = tmp.path().join("run");
    let options = RunOptions {
        log: log.clone(),
        out: out.clone(),
        ingest: Default::default(),
        face_size: Some(16),
        filter: Filter::Bilinear,
        odometry: Default::default(),
        dense_map: Default::default(),
        ground_truth: None,
        colorize: Default::default(),
        gt_colours: None,
        prism: Default::default(),
        keyframes: KeyframeParams {
            method,
            ..Default::default()
        },
        sfm: None,
        align: Default::default(),
        ground_truth_frames: None,
        train: None,
    };
    pipeline::run(&Compute::Cpu, &options).unwrap();
    serde_json::from_slice(&std::fs::read(out.join("keyframes/keyframes.json")).unwrap()).unwrap()
}

#[test]
fn more_keyframes_while_moving_than_while_standing_still() {
    for method in [KeyframeMethod::Overlap, KeyframeMethod::Motion] {
        let keys = keyframes_of(method);
        // The rig stands still from 1.6 s to 2.6 s: frames 17..=25.
        let still = keys.iter().filter(|&&k| (17..=25).contains(&k)).count();
        // Frames 30..40: accelerating into the left turn (it starts near 3.3 s).
        let moving = keys.iter().filter(|&&k| (30..40).contains(&k)).count();
        eprintln!("{method:?}: keyframes {keys:?}");
        assert_eq!(keys[0], 0);
        assert_eq!(
            still, 0,
            "{method:?}: keyframes while standing still: {keys:?}"
        );
        assert!(
            moving >= 3,
            "{method:?}: too few keyframes while moving: {keys:?}"
        );
    }
}
