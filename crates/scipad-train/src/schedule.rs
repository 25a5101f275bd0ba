//! The learning-rate schedule: a step schedule on epochs (PyTorch `MultiStepLR`).
//! Monodepth2 / the released SCIPaD configuration: `StepLR(step_size=15, gamma=0.1)`;
//! the paper's text: 30 epochs with the rate divided by 10 for the last 5 (milestone 25).

/// Learning rate for `epoch` (0-based): `base · gamma^(milestones passed)`.
pub fn learning_rate(base: f64, milestones: &[u32], gamma: f64, epoch: u32) -> f64 {
    let passed = milestones.iter().filter(|&&m| epoch >= m).count() as i32;
    base * gamma.powi(passed)
}
