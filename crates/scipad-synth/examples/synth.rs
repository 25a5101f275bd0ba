//! `cargo run -p scipad-synth --example synth -- OUT [PRESET] [DRIVES] [FRAMES] [SEED]`:
//! generates a dataset and prints its summary (the `scipad synth` command does the same
//! with proper argument parsing).

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let Some(out) = args.first() else {
        eprintln!("usage: synth OUT [PRESET] [DRIVES] [FRAMES] [SEED]");
        std::process::exit(2);
    };
    let mut opts = scipad_synth::SynthOptions::new(out);
    let parse = |i: usize, name: &str| -> Option<usize> {
        args.get(i).map(|s| {
            s.parse().unwrap_or_else(|_| {
                eprintln!("{name} `{s}` is not a number");
                std::process::exit(2)
            })
        })
    };
    if let Some(p) = args.get(1) {
        opts.preset = p.parse().unwrap_or_else(|e| {
            eprintln!("{e}");
            std::process::exit(2)
        });
    }
    opts.drives = parse(2, "DRIVES").unwrap_or(opts.drives);
    opts.frames_per_drive = parse(3, "FRAMES").unwrap_or(opts.frames_per_drive);
    opts.seed = parse(4, "SEED").map(|s| s as u64).unwrap_or(opts.seed);
    match scipad_synth::generate(&opts, &|_, _| {}) {
        Ok(s) => println!("{s}"),
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(1);
        }
    }
}
