//! `scipad-decode`: one decode worker. Started by a trainer's `DecodePool::spawn`, or as a
//! sidecar: `scipad-decode --pool NAME --slot I --config decode.json`.

fn main() -> std::process::ExitCode {
    scipad_decode::cli::main_with_args(std::env::args_os())
}
