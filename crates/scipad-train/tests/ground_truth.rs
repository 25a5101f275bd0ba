//! The conventions that join data and objective (frame order, K at the training size, the
//! direction of the relative pose, disparity ↔ depth), checked with the synthetic set's
//! ground truth: the true depth and the true camera motion must explain the frames far better
//! than no motion or a reversed motion does.

use burn::tensor::{Tensor, TensorData};
use scipad_synth::output::poses_cam2_path;
use scipad_synth::{generate, SynthOptions};
use scipad_train::backend::open_device;
use scipad_train::batch::{invert_4x4, HostBatch};
use scipad_train::config::BackendKind;
use scipad_train::probe::ground_truth_path;
use scipad_train::step::TrainStep;
use scipad_train::trainer::open_training_data;
use scipad_train::TrainConfig;
use scipad_objective::loss::LossInputs;

type M4 = [[f32; 4]; 4];

fn mul(a: &M4, b: &M4) -> M4 {
    let mut c = [[0f32; 4]; 4];
    for r in 0..4 {
        for k in 0..4 {
            c[r][k] = (0..4).map(|i| a[r][i] * b[i][k]).sum();
        }
    }
    c
}

fn read_poses(path: &std::path::Path) -> Vec<M4> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| {
            let v: Vec<f32> = l.split_whitespace().map(|x| x.parse().unwrap()).collect();
            let mut m = [[0f32; 4]; 4];
            for r in 0..3 {
                for c in 0..4 {
                    m[r][c] = v[4 * r + c];
                }
            }
            m[3][3] = 1.0;
            m
        })
        .collect()
}

#[test]
fn true_depth_and_motion_explain_the_frames() {
    let dir = tempfile::tempdir().unwrap();
    let mut synth = SynthOptions::new(dir.path());
    synth.drives = 1;
    synth.frames_per_drive = 6;
    synth.size = Some((192, 64));
    generate(&synth, &|_, _| {}).unwrap();
    let config = TrainConfig::load(
        None,
        &[
            format!("data.path={:?}", dir.path().display().to_string()),
            "data.intrinsics=calibration".into(),
            "data.augment=false".into(),
            "data.height=64".into(),
            "data.width=192".into(),
        ],
    )
    .unwrap();
    let loader = open_training_data(&config).unwrap();
    let samples: Vec<_> = (0..2).map(|i| loader.load(i).unwrap()).collect();
    let batch = HostBatch::from_samples(&samples).unwrap();
    let device = open_device(BackendKind::Flex).unwrap();
    let on_device = batch.to_device(&device);

    let drive = samples[0].id.split_whitespace().next().unwrap().to_string();
    let poses = read_poses(&poses_cam2_path(dir.path(), 0));
    assert!(drive.ends_with("drive_0000_sync") || drive.contains("drive_0001"), "{drive}");
    let step = TrainStep::from_config(&config);
    let (min_d, max_d) = (config.model.min_depth, config.model.max_depth);

    // Ground-truth depth as the sigmoid disparity the objective expects (sky: 0 = max depth).
    let mut disp = Vec::new();
    for s in &samples {
        let gt = scipad_data::depth_png::read_depth_png(ground_truth_path(dir.path(), &s.id).unwrap()).unwrap();
        disp.extend(gt.data.iter().map(|&d| {
            if d <= 0.0 { 0.0 } else { ((1.0 / d as f64 - 1.0 / max_d) / (1.0 / min_d - 1.0 / max_d)) as f32 }
        }));
    }
    let disp = Tensor::<4>::from_data(TensorData::new(disp, [2, 1, 64, 192]), &device);
    let frame_of = |id: &str| -> usize { id.split_whitespace().nth(1).unwrap().parse().unwrap() };

    // Per source offset, T_src<-tgt = inv(T_w_src) · T_w_tgt (Monodepth2's cam_T_cam).
    let transforms = |reverse: bool, identity: bool| -> Vec<Tensor<3>> {
        [-1i32, 1]
            .iter()
            .map(|&o| {
                let mut flat: Vec<f32> = Vec::new();
                for s in &samples {
                    let t = frame_of(&s.id);
                    let src = (t as i32 + o) as usize;
                    let m = if identity {
                        invert_4x4(&poses[t]).map(|i| mul(&i, &poses[t])).unwrap()
                    } else if reverse {
                        mul(&invert_4x4(&poses[t]).unwrap(), &poses[src])
                    } else {
                        mul(&invert_4x4(&poses[src]).unwrap(), &poses[t])
                    };
                    flat.extend(m.iter().flatten());
                }
                Tensor::from_data(TensorData::new(flat, [2, 4, 4]), &device)
            })
            .collect()
    };
    let loss = |tf: Vec<Tensor<3>>| -> f32 {
        let out = step
            .loss
            .clone()
            .with_num_scales(1)
            .with_automask(false)
            .compute(LossInputs {
                target: on_device.frames[0].clone(),
                target_pyramid: None,
                sources: vec![on_device.frames[1].clone(), on_device.frames[2].clone()],
                disparities: vec![disp.clone()],
                k: on_device.k.clone(),
                inv_k: on_device.inv_k.clone(),
                transforms: tf,
            })
            .unwrap();
        out.photometric.into_scalar()
    };
    let truth = loss(transforms(false, false));
    let still = loss(transforms(false, true));
    let reversed = loss(transforms(true, false));
    eprintln!("photometric: truth {truth:.4}, no motion {still:.4}, reversed motion {reversed:.4}");
    assert!(truth < 0.6 * still && truth < 0.6 * reversed, "truth {truth}, still {still}, reversed {reversed}");
}
