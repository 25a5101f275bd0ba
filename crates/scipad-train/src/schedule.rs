//! The learning-rate schedule: a step schedule on epochs (PyTorch `MultiStepLR`).
//! Monodepth2 / the released SCIPaD configuration: `StepLR(step_size=15, gamma=0.1)`;
//! the paper's text: 30 epochs with the rate divided by 10 for the last 5 (milestone 25).

/// Learning rate for `epoch` (0-based): `base · gamma^(milestones passed)`.
pub fn learning_rate(base: f64, milestones: &[u32], gamma: f64, epoch: u32) -> f64 {
    let passed = milestones.iter().filter(|&&m| epoch >= m).count() as i32;
    base * gamma.powi(passed)
}

/// The learning rate of `epoch` (0-based) for a run configured by `config`: the step
/// schedule, started again at `optim.freeze_teacher_epoch` in the multi-frame framework
/// (ManyDepth's `freeze_teacher` builds a new Adam at the base rate and a new `StepLR`, so
/// epochs 15-19 of its 20 run at the base rate again).
pub fn learning_rate_at(config: &crate::TrainConfig, epoch: u32) -> f64 {
    let o = &config.optim;
    let freeze = teacher_freeze_epoch(config);
    let epoch = match freeze {
        Some(f) if epoch >= f => epoch - f,
        _ => epoch,
    };
    learning_rate(o.learning_rate, &o.lr_milestones, o.lr_gamma, epoch)
}

/// The epoch the teacher freezes at, if it does in this configuration.
pub fn teacher_freeze_epoch(config: &crate::TrainConfig) -> Option<u32> {
    let f = config.optim.freeze_teacher_epoch;
    (f > 0 && config.model.depth == crate::config::DepthNetKind::Manydepth).then_some(f)
}
