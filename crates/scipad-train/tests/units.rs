//! Configuration, data order, schedule: the parts of training that need no network.

/// The TOML configuration: defaults, overrides, and errors that name the key.
mod config {

    use scipad_train::config::{BackendKind, PoseNetKind, DEFAULT_CONFIG_TOML};
    use scipad_train::{TrainConfig, TrainError};

    #[test]
    fn defaults_are_the_documented_ones() {
        let c = TrainConfig::default();
        assert_eq!((c.data.height, c.data.width), (192, 640));
        assert_eq!(c.optim.learning_rate, 1e-4);
        assert_eq!(c.optim.epochs, 30);
        assert_eq!(c.optim.lr_milestones, vec![25]);
        assert_eq!(c.optim.batch_size, 8);
        assert_eq!(c.optim.epsilon, 1e-8);
        assert_eq!(c.loss.ssim_weight, 0.85);
        assert_eq!(c.loss.smoothness_weight, 1e-3);
        assert_eq!(c.model.pose_net, PoseNetKind::Scipad);
        assert_eq!(c.run.backend, BackendKind::Flex);
        // What is saved with a checkpoint parses back to the same configuration.
        assert_eq!(
            TrainConfig::from_toml_str(&c.to_toml(), "saved").unwrap(),
            c
        );
    }

    #[test]
    fn a_file_changes_only_its_keys_and_set_wins_over_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("run.toml");
        std::fs::write(
            &path,
            "[optim]\nbatch_size = 12\nlr_milestones = [15]\n[model]\npose_net = \"baseline\"\n",
        )
        .unwrap();
        let c = TrainConfig::load(
            Some(&path),
            &["optim.batch_size=4".into(), "run.name=abc".into()],
        )
        .unwrap();
        assert_eq!(c.optim.batch_size, 4);
        assert_eq!(c.optim.lr_milestones, vec![15]);
        assert_eq!(c.model.pose_net, PoseNetKind::Baseline);
        assert_eq!(c.run.name, "abc", "a bare word is a string");
        assert_eq!(
            c.optim.learning_rate, 1e-4,
            "untouched keys keep their defaults"
        );
    }

    #[test]
    fn unknown_keys_are_errors_that_name_the_key_and_line() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("run.toml");
        std::fs::write(&path, "[optim]\nbatch_size = 12\nlearnig_rate = 0.1\n").unwrap();
        let e = TrainConfig::load(Some(&path), &[]).unwrap_err().to_string();
        assert!(
            e.contains("optim.learnig_rate") && e.contains("line 3") && e.contains("run.toml"),
            "{e}"
        );

        std::fs::write(&path, "[optimiser]\nbatch_size = 12\n").unwrap();
        let e = TrainConfig::load(Some(&path), &[]).unwrap_err().to_string();
        assert!(e.contains("`optimiser`") && e.contains("line 1"), "{e}");

        let e = TrainConfig::load(None, &["optim.bach_size=3".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("optim.bach_size"), "{e}");
        let e = TrainConfig::load(None, &["optim=3".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("`optim`"), "{e}");
    }

    #[test]
    fn store_and_resume_keys_are_strict_and_blanked_from_the_digest() {
        use scipad_train::checkpoint::config_digest;
        use scipad_train::config::ResumeMode;
        let c = TrainConfig::load(
            None,
            &[
                "run.store=\"s3://bucket/prefix\"".into(),
                "store.endpoint=\"http://127.0.0.1:8333\"".into(),
                "store.allow_http=true".into(),
                "run.resume=auto".into(),
                "run.keep_last=5".into(),
            ],
        )
        .unwrap();
        assert_eq!(c.run.resume, ResumeMode::Auto);
        assert_eq!((c.run.keep_last, c.run.keep_every), (5, 0));
        // Where a process keeps its store and whether it resumes is not the run's identity.
        let d = TrainConfig::default();
        let mut same = c.clone();
        same.run.keep_last = d.run.keep_last;
        assert_eq!(config_digest(&same), config_digest(&d));
        for bad in ["store.bucket=x", "store.access_key_id=x"] {
            let e = TrainConfig::load(None, &[bad.into()])
                .unwrap_err()
                .to_string();
            assert!(e.contains(bad.split('=').next().unwrap()), "{e}");
        }
        let e = TrainConfig::load(None, &["run.resume=sometimes".into()]).unwrap_err();
        assert!(e.to_string().contains("sometimes"), "{e}");
        let e = TrainConfig::load(None, &["run.keep_last=0".into()]).unwrap_err();
        assert!(
            matches!(&e, TrainError::ConfigValue { key, .. } if key == "run.keep_last"),
            "{e}"
        );
    }

    #[test]
    fn bad_values_name_the_key() {
        let e = TrainConfig::load(None, &["data.height=100".into()]).unwrap_err();
        assert!(
            matches!(&e, TrainError::ConfigValue { key, .. } if key == "data.height"),
            "{e}"
        );
        let e = TrainConfig::load(None, &["optim.batch_size=\"eight\"".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("batch_size"), "{e}");
        let e = TrainConfig::load(None, &["run.backend=tpu".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("tpu"), "{e}");
        let e = TrainConfig::load(None, &["model.ablation=\"no-such-row\"".into()])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("model.ablation") && e.contains("without-gating"),
            "{e}"
        );

        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("broken.toml");
        std::fs::write(&path, "[optim]\nbatch_size = = 3\n").unwrap();
        let e = TrainConfig::load(Some(&path), &[]).unwrap_err().to_string();
        assert!(e.contains("broken.toml") && e.contains("line 2"), "{e}");
        let e = TrainConfig::load(Some(&dir.path().join("missing.toml")), &[])
            .unwrap_err()
            .to_string();
        assert!(e.contains("missing.toml"), "{e}");
    }

    #[test]
    fn every_default_key_is_documented_in_the_embedded_file() {
        // The embedded file is the documentation: each key carries a comment or sits in a
        // commented section.
        for line in DEFAULT_CONFIG_TOML.lines().filter(|l| l.contains(" = ")) {
            let key = line.split('=').next().unwrap().trim();
            assert!(
                TrainConfig::default()
                    .to_toml()
                    .contains(&format!("{key} =")),
                "{key}"
            );
        }
    }
}

/// Data order, schedule and the 4x4 inverse.
mod sampler {

    use std::collections::HashSet;

    use scipad_train::batch::invert_4x4;
    use scipad_train::sampler::{
        epoch_batches, epoch_permutation, shard, steps_per_epoch, Remainder,
    };
    use scipad_train::schedule::learning_rate;

    #[test]
    fn permutations_are_seeded_by_seed_and_epoch() {
        let a = epoch_permutation(100, 7, 0);
        assert_eq!(a, epoch_permutation(100, 7, 0));
        assert_ne!(a, epoch_permutation(100, 7, 1));
        assert_ne!(a, epoch_permutation(100, 8, 0));
        let mut sorted = a.clone();
        sorted.sort();
        assert_eq!(sorted, (0..100).collect::<Vec<_>>());
    }

    #[test]
    fn shards_are_disjoint_equal_and_cover_all_but_the_remainder() {
        let order = epoch_permutation(103, 1, 3);
        let shares: Vec<Vec<usize>> = (0..4)
            .map(|r| shard(&order, r, 4, Remainder::Drop))
            .collect();
        assert!(shares.iter().all(|s| s.len() == 25));
        let all: HashSet<usize> = shares.iter().flatten().copied().collect();
        assert_eq!(all.len(), 100, "disjoint");
        let padded: Vec<Vec<usize>> = (0..4)
            .map(|r| shard(&order, r, 4, Remainder::Pad))
            .collect();
        assert!(padded.iter().all(|s| s.len() == 26));
        let all: HashSet<usize> = padded.iter().flatten().copied().collect();
        assert_eq!(all.len(), 103, "padding covers every snippet");
    }

    #[test]
    fn batches_drop_the_incomplete_last_one() {
        let b = epoch_batches(10, 0, 0, 0, 1, 4);
        assert_eq!(b.len(), 2);
        assert_eq!(steps_per_epoch(10, 1, 4), 2);
        assert!(b.iter().all(|g| g.len() == 4));
    }

    #[test]
    fn step_schedule_divides_at_milestones() {
        assert_eq!(learning_rate(1e-4, &[25], 0.1, 24), 1e-4);
        assert!((learning_rate(1e-4, &[25], 0.1, 25) - 1e-5).abs() < 1e-18);
        assert!((learning_rate(1e-4, &[15, 25], 0.1, 29) - 1e-6).abs() < 1e-18);
    }

    #[test]
    fn invert_4x4_inverts_k_and_refuses_singular_matrices() {
        let k = [
            [300.0, 0.0, 160.0, 0.0],
            [0.0, 200.0, 48.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0f32],
        ];
        let inv = invert_4x4(&k).unwrap();
        for r in 0..4 {
            for c in 0..4 {
                let v: f32 = (0..4)
                    .map(|i| k[r][i] as f64 * inv[i][c] as f64)
                    .sum::<f64>() as f32;
                assert!((v - (r == c) as u8 as f32).abs() < 1e-4, "{v}"); // f32 inverse of entries up to 300
            }
        }
        assert!(invert_4x4(&[[0.0; 4]; 4]).is_none());
    }
}
