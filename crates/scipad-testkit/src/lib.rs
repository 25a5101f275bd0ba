//! Test helpers shared by the workspace's integration tests (a dev-dependency only).

pub mod process;
pub mod seaweed;
