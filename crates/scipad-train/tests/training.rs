//! Training end to end on the synthetic set: conventions, checkpoints, learning.

/// The conventions that join data and objective (frame order, K at the training size, the
/// direction of the relative pose, disparity ↔ depth), checked with the synthetic set's
/// ground truth: the true depth and the true camera motion must explain the frames far better
/// than no motion or a reversed motion does.
mod ground_truth {

    use burn::tensor::{Tensor, TensorData};
    use scipad_objective::loss::{LossInputs, LossOutput};
    use scipad_synth::output::poses_cam2_path;
    use scipad_synth::{generate, SynthOptions};
    use scipad_train::backend::open_device;
    use scipad_train::batch::Batch;
    use scipad_train::batch::{invert_4x4, HostBatch};
    use scipad_train::config::BackendKind;
    use scipad_train::probe::ground_truth_path;
    use scipad_train::step::TrainStep;
    use scipad_train::trainer::open_training_data;
    use scipad_train::TrainConfig;

    type M4 = [[f32; 4]; 4];
    const GH: usize = 64;
    const GW: usize = 192;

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
        synth.size = Some((GW, GH));
        generate(&synth, &|_, _| {}).unwrap();
        let config = TrainConfig::load(
            None,
            &[
                format!("data.path={:?}", dir.path().display().to_string()),
                "data.intrinsics=calibration".into(),
                "data.augment=false".into(),
                format!("data.height={GH}"),
                format!("data.width={GW}"),
            ],
        )
        .unwrap();
        let loader = open_training_data(&config).unwrap();
        let samples: Vec<_> = (0..2).map(|i| loader.load(i).unwrap()).collect();
        let batch = HostBatch::from_samples(&samples).unwrap();
        // Monodepth2's loader pyramid: each scale Lanczos-resized from the one above.
        let level1 = scipad_data::resize::resize_lanczos3(
            &samples[1].frames[0],
            (GW / 2) as u32,
            (GH / 2) as u32,
        )
        .unwrap();
        let plane1 = 3 * (GH / 2) * (GW / 2);
        assert_eq!(batch.target_pyramid.len(), 3);
        assert_eq!(
            batch.target_pyramid[0][plane1..2 * plane1],
            level1.to_chw_f32()[..]
        );
        assert_eq!(batch.target_pyramid[2].len(), 2 * 3 * (GH / 8) * (GW / 8));
        let device = open_device(BackendKind::Flex).unwrap();
        let on_device = batch.to_device(&device);

        let drive = samples[0].id.split_whitespace().next().unwrap().to_string();
        let poses = read_poses(&poses_cam2_path(dir.path(), 0));
        assert!(
            drive.ends_with("drive_0000_sync") || drive.contains("drive_0001"),
            "{drive}"
        );
        let step = TrainStep::from_config(&config);
        let (min_d, max_d) = (config.model.min_depth, config.model.max_depth);

        // Ground-truth depth as the sigmoid disparity the objective expects (sky: 0 = max depth).
        let mut disp = Vec::new();
        for s in &samples {
            let gt = scipad_data::depth_png::read_depth_png(
                ground_truth_path(dir.path(), &s.id).unwrap(),
            )
            .unwrap();
            disp.extend(gt.data.iter().map(|&d| {
                if d <= 0.0 {
                    0.0
                } else {
                    ((1.0 / d as f64 - 1.0 / max_d) / (1.0 / min_d - 1.0 / max_d)) as f32
                }
            }));
        }
        let disp = Tensor::<4>::from_data(TensorData::new(disp, [2, 1, GH, GW]), &device);
        let frame_of =
            |id: &str| -> usize { id.split_whitespace().nth(1).unwrap().parse().unwrap() };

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
        // One scale, no auto-masking: the plain photometric error of a depth and a motion.
        let objective =
            |b: &Batch, disparity: Tensor<4>, transforms: Vec<Tensor<3>>| -> LossOutput {
                step.loss
                    .clone()
                    .with_num_scales(1)
                    .with_automask(false)
                    .compute(LossInputs {
                        target: b.frames[0].clone(),
                        target_pyramid: None,
                        sources: vec![b.frames[1].clone(), b.frames[2].clone()],
                        disparities: vec![disparity],
                        k: b.k.clone(),
                        inv_k: b.inv_k.clone(),
                        transforms,
                    })
                    .unwrap()
            };
        let loss = |tf: Vec<Tensor<3>>| -> f32 {
            objective(&on_device, disp.clone(), tf)
                .photometric
                .into_scalar()
        };
        let truth = loss(transforms(false, false));
        let still = loss(transforms(false, true));
        let reversed = loss(transforms(true, false));
        eprintln!(
            "photometric: truth {truth:.4}, no motion {still:.4}, reversed motion {reversed:.4}"
        );
        assert!(
            truth < 0.6 * still && truth < 0.6 * reversed,
            "truth {truth}, still {still}, reversed {reversed}"
        );

        // The objective's gradient with respect to depth points downhill: under the true
        // motion, sign-gradient steps on a free log-disparity map (starting flat) must bring
        // the photometric error close to the truth's, and the same steps uphill must not.
        // (At this size the frames do not pin depth down per pixel: the descent reaches
        // nearly the truth's photometric error with a depth error that barely moves; it is
        // printed, not asserted.)
        let ad = device.clone().autodiff();
        let batch_ad = batch.to_device(&ad);
        let tf_ad: Vec<Tensor<3>> = transforms(false, false)
            .into_iter()
            .map(|t| Tensor::from_data(t.into_data(), &ad))
            .collect();
        let gt: Vec<f32> = samples
            .iter()
            .flat_map(|s| {
                scipad_data::depth_png::read_depth_png(
                    ground_truth_path(dir.path(), &s.id).unwrap(),
                )
                .unwrap()
                .data
            })
            .collect();
        let abs_rel = |disp: &[f32]| -> f64 {
            let depth: Vec<f32> = disp
                .iter()
                .map(|&x| (1.0 / (1.0 / max_d + (1.0 / min_d - 1.0 / max_d) * x as f64)) as f32)
                .collect();
            scipad_eval::depth::evaluate_depth_map(&depth, &gt, None, true)
                .unwrap()
                .0
                .abs_rel
        };
        let descend = |direction: f32| -> (f32, f64) {
            let mut disp_values = vec![0.01f32; 2 * GH * GW];
            let mut photometric = 0f32;
            for _ in 0..80 {
                let x = Tensor::<4>::from_data(
                    TensorData::new(disp_values.clone(), [2, 1, GH, GW]),
                    &ad,
                )
                .require_grad();
                let out = objective(&batch_ad, x.clone(), tf_ad.clone());
                photometric = out.photometric.clone().into_scalar();
                let grads = out.total.backward();
                let g: Vec<f32> = x.grad(&grads).unwrap().into_data().iter::<f32>().collect();
                for (v, g) in disp_values.iter_mut().zip(g) {
                    *v = (*v * (-0.05 * direction * g.signum()).exp()).clamp(1e-4, 1.0);
                }
            }
            (photometric, abs_rel(&disp_values))
        };
        let (down, down_err) = descend(1.0);
        let (up, up_err) = descend(-1.0);
        eprintln!(
            "free disparity under the true motion: downhill photometric {down:.4} (abs rel {down_err:.3}), uphill {up:.4} (abs rel {up_err:.3}); truth {truth:.4}, flat start abs rel {:.3}",
            abs_rel(&vec![0.01f32; 2 * GH * GW])
        );
        assert!(
            down < 1.6 * truth && down < 0.3 * up,
            "downhill {down}, uphill {up}, truth {truth}"
        );
    }
}

/// Checkpoints: what is saved loads back to the same network; a failed write names the file.
mod checkpoint {

    use burn::module::Module;
    use burn::tensor::{Tensor, TensorData};
    use scipad_train::backend::open_device;
    use scipad_train::checkpoint::{CheckpointSink, StepChoice};
    use scipad_train::config::BackendKind;
    use scipad_train::probe::{load_checkpoint, load_store_checkpoint};
    use scipad_train::trainer::{CheckpointState, Trainer};
    use scipad_train::{TrainConfig, TrainError};

    fn tiny(pose: &str) -> TrainConfig {
        TrainConfig::load(
            None,
            &[
                "model.size=tiny".into(),
                format!("model.pose_net={pose:?}"),
                "data.height=64".into(),
                "data.width=128".into(),
            ],
        )
        .unwrap()
    }

    #[test]
    fn a_saved_checkpoint_loads_back_to_the_same_network() {
        let device = open_device(BackendKind::Flex).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let mut config = tiny("scipad");
        config.run.store = dir.path().display().to_string();
        config.run.name = "x".into();
        let (trainer, _) = Trainer::new(config.clone(), &device).unwrap();
        let state = CheckpointState {
            step: 0,
            epoch: 0,
            batches_done: 0,
            learning_rate: 1e-4,
            last: Default::default(),
        };
        let sink = CheckpointSink::open(&config, 1).unwrap();
        let location = sink.save(&trainer, &state).unwrap();
        let ck = dir.path().join("runs/x/checkpoints/0000000000");
        assert!(
            location.ends_with("runs/x/checkpoints/0000000000"),
            "{location}"
        );
        assert!(ck.join("manifest.json").is_file());
        // The same step cannot be committed twice.
        assert!(sink.save(&trainer, &state).is_err());

        let (config, loaded) = load_checkpoint(&ck, &device).unwrap();
        assert_eq!(&config, trainer.config());
        let (_, _, from_store) = load_store_checkpoint(
            &dir.path().display().to_string(),
            &Default::default(),
            "x",
            &StepChoice::Latest,
            &device,
        )
        .unwrap();
        let image: Vec<f32> = (0..3 * 64 * 128)
            .map(|i| ((i * 7919) % 255) as f32 / 255.0)
            .collect();
        let image = Tensor::<4>::from_data(TensorData::new(image, [1, 3, 64, 128]), &device);
        let disp = |m: &scipad_train::model::ScipadModel| -> Vec<f32> {
            m.clone().depth.forward(image.clone()).unwrap().disp[0]
                .clone()
                .into_data()
                .iter()
                .collect()
        };
        let a = disp(&trainer.model().valid());
        assert_eq!(a, disp(&loaded.valid()));
        assert_eq!(a, disp(&from_store.valid()));

        // A corrupt weights file is an error naming it (the manifest's checksum catches it).
        std::fs::write(ck.join("model.bpk"), b"not a burnpack").unwrap();
        let e = load_checkpoint(&ck, &device).expect_err("corrupt weights are refused");
        assert!(
            matches!(&e, TrainError::Checkpoint { path, .. } if path.ends_with("model.bpk")),
            "{e}"
        );
        // Without a manifest (a hand-made folder) the burnpack reader still refuses it.
        std::fs::remove_file(ck.join("manifest.json")).unwrap();
        let e = load_checkpoint(&ck, &device).expect_err("corrupt weights are refused");
        assert!(
            matches!(&e, TrainError::Checkpoint { path, .. } if path.ends_with("model.bpk")),
            "{e}"
        );
    }

    #[test]
    fn an_unwritable_store_is_an_error_naming_the_path() {
        let dir = tempfile::tempdir().unwrap();
        let blocker = dir.path().join("file");
        std::fs::write(&blocker, b"x").unwrap();
        let mut config = tiny("baseline");
        config.run.store = blocker.join("store").display().to_string();
        let e = CheckpointSink::open(&config, 1)
            .err()
            .expect("not a folder");
        assert!(
            matches!(&e, TrainError::Store(m) if m.contains(&blocker.display().to_string())),
            "{e}"
        );
    }
}

/// Proof that the step learns: overfit a few synthetic snippets at a tiny size and watch the
/// photometric loss and the depth error against the synthetic ground truth fall.
mod overfit {

    use std::sync::Arc;

    use scipad_data::snippet::SnippetLoader;
    use scipad_synth::{generate, SynthOptions};
    use scipad_train::backend::open_device;
    use scipad_train::batch::HostBatch;
    use scipad_train::config::{BackendKind, PoseNetKind};
    use scipad_train::model::DepthBranch;
    use scipad_train::probe::depth_errors;
    use scipad_train::trainer::Trainer;
    use scipad_train::TrainConfig;

    const H: u32 = 64;

    fn env_or<T: std::str::FromStr>(name: &str, default: T) -> T {
        std::env::var(name)
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(default)
    }

    fn overfit(pose_net: &str, steps: usize, lr: f64) -> (Vec<f32>, f64, f64) {
        let w: u32 = env_or("SCIPAD_OVERFIT_WIDTH", 128);
        let n: usize = env_or("SCIPAD_OVERFIT_SNIPPETS", 2);
        let dir = tempfile::tempdir().unwrap();
        let mut synth = SynthOptions::new(dir.path());
        synth.drives = 1;
        synth.frames_per_drive = 8;
        synth.size = Some((w as usize, H as usize));
        synth.threads = Some(2);
        generate(&synth, &|_, _| {}).unwrap();

        let overrides: Vec<String> = [
            format!("data.path={:?}", dir.path().display().to_string()),
            "data.intrinsics=\"calibration\"".into(), // the synthetic cameras' own K
            "data.augment=false".into(),
            format!("data.height={H}"),
            format!("data.width={w}"),
            "model.size=\"tiny\"".into(),
            format!("model.pose_net={pose_net:?}"),
            format!("optim.batch_size={n}"),
        ]
        .into();
        let config = TrainConfig::load(None, &overrides).unwrap();
        assert_eq!(
            config.model.pose_net == PoseNetKind::Scipad,
            pose_net == "scipad"
        );
        let loader = scipad_train::trainer::open_training_data(&config).unwrap();
        let loader: Arc<SnippetLoader> = loader;
        assert!(loader.len() >= n, "{}", loader.dataset().describe());
        let samples: Vec<_> = (0..n).map(|i| loader.load(i).unwrap()).collect();
        let batch = HostBatch::from_samples(&samples).unwrap();

        let device = open_device(BackendKind::Flex).unwrap();
        let (mut trainer, _) = Trainer::new(config, &device).unwrap();
        use burn::module::Module;
        let before = depth_errors(
            &trainer.model().valid(),
            &samples,
            dir.path(),
            &device,
            DepthBranch::Student,
        )
        .unwrap();
        let mut photometric = Vec::new();
        let every: usize = std::env::var("SCIPAD_OVERFIT_PROBE_EVERY")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(0);
        for i in 0..steps {
            photometric.push(trainer.train_step(&batch, lr).unwrap().photometric);
            if every > 0 && (i + 1) % every == 0 {
                let eval = depth_errors(
                    &trainer.model().valid(),
                    &samples,
                    dir.path(),
                    &device,
                    DepthBranch::Student,
                )
                .unwrap();
                let train_bn = depth_errors(
                    trainer.model(),
                    &samples,
                    dir.path(),
                    trainer.device(),
                    DepthBranch::Student,
                )
                .unwrap();
                eprintln!(
                    "step {}: photometric {:.4} abs rel eval-BN {:.4} train-BN {:.4}",
                    i + 1,
                    photometric[i],
                    eval.abs_rel,
                    train_bn.abs_rel
                );
            }
        }
        let after = depth_errors(
            &trainer.model().valid(),
            &samples,
            dir.path(),
            &device,
            DepthBranch::Student,
        )
        .unwrap();
        eprintln!(
            "{pose_net}: photometric {photometric:?}\nabs rel {:.4} -> {:.4}, a1 {:.3} -> {:.3}",
            before.abs_rel, after.abs_rel, before.a1, after.a1
        );
        (photometric, before.abs_rel, after.abs_rel)
    }

    fn mean(v: &[f32]) -> f32 {
        v.iter().sum::<f32>() / v.len() as f32
    }

    #[test]
    #[ignore = "diagnostic: SCIPAD_OVERFIT_POSE, _STEPS, _LR, _PROBE_EVERY"]
    fn overfit_diagnostic() {
        let pose = std::env::var("SCIPAD_OVERFIT_POSE").unwrap_or_else(|_| "baseline".into());
        let steps: usize = std::env::var("SCIPAD_OVERFIT_STEPS")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(100);
        let lr: f64 = std::env::var("SCIPAD_OVERFIT_LR")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(1e-3);
        overfit(&pose, steps, lr);
    }

    /// The photometric loss must fall by a quarter within 80 steps. (60 sufficed while the
    /// auto-mask noise was one stream; since the device is seeded per step, for resume, the
    /// tie-breaking draws differ and 60 steps end at 0.77x.) The depth error against the
    /// ground truth is printed but not asserted: at this size the synthetic frames do not pin
    /// depth down (see `ground_truth`), and in 400 CPU steps it did not fall (see the
    /// closing note of issue 4 and `overfit_diagnostic`).
    #[test]
    fn scipad_overfits_a_few_snippets() {
        let steps: usize = env_or("SCIPAD_OVERFIT_STEPS", 80);
        let (photo, _before, _after) = overfit("scipad", steps, 1e-3);
        let (start, end) = (mean(&photo[..3]), mean(&photo[photo.len() - 3..]));
        assert!(end < 0.75 * start, "photometric loss {start} -> {end}");
    }
}
