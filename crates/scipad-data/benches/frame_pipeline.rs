//! Frame pipeline benchmark: read + decode + resize + augment (+ to-tensor), frames per
//! second on ONE core, for 375x1242 KITTI-size PNG and JPEG frames to 192x640.
//!
//! The same folder is timed by `benches/python/frame_pipeline.py` (Pillow + torchvision,
//! what Monodepth2 users run); `benches/run_frame_pipeline.sh` runs both and prints a table.
//!
//! ```text
//! frame_pipeline write DIR [--frames N] [--photo PATH]   write DIR/png/*.png, DIR/jpg/*.jpg
//! frame_pipeline run DIR [--passes P] [--json FILE]      time the pipeline over DIR
//! frame_pipeline                                          both, in a temporary folder
//! ```
//! (`cargo bench` appends `--bench`; it is ignored.)
//!
//! # Work per frame (identical in the Python script)
//! 1. read the file into memory;
//! 2. decode to RGB8 (`Image.open(path).convert("RGB")`);
//! 3. Lanczos resize to 640x192 (`.resize((640, 192), Image.LANCZOS)`);
//! 4. horizontal flip of the resized frame, and colour jitter with freshly drawn factors and
//!    order (`ColorJitter(0.2, 0.2, 0.2, 0.1)`) on every frame: the worst case, where
//!    training draws each with p = 0.5;
//! 5. to-tensor of both the plain and the jittered frame (`transforms.ToTensor()`), as
//!    Monodepth2 keeps both.
//!
//! Single-threaded by construction (no rayon in this path); run it pinned with
//! `taskset -c 0` for a per-core number.
//!
//! # Input frames
//! The real street photo `../shared/data/images/monodepth2_test_image.jpg` (638x235) upscaled
//! to 1242x375 with Lanczos, shifted a few pixels per frame and with mild per-frame sensor
//! noise (sigma ~2 levels), so PNG sizes are close to real KITTI frames (which carry sensor
//! noise). Without the photo, a procedural street (sky, facades with windows, asphalt road,
//! lane marks) is drawn instead. PNGs use the png crate's default compression, JPEGs quality 95.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use scipad_data::augment::{self, AugmentConfig, AugmentDraw};
use scipad_data::decode::{decode_file, decode_rgb8, Rgb8Image};
use scipad_data::resize::LanczosResizer;

const SRC_W: u32 = 1242;
const SRC_H: u32 = 375;
const OUT_W: u32 = 640;
const OUT_H: u32 = 192;

fn main() {
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| a != "--bench")
        .collect();
    if let Err(e) = real_main(&args) {
        eprintln!("frame_pipeline: {e}");
        std::process::exit(1);
    }
}

fn real_main(args: &[String]) -> Result<(), String> {
    let flag = |name: &str| -> Option<String> {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1).cloned())
    };
    let frames: usize = flag("--frames")
        .map(|v| v.parse().map_err(|_| format!("bad --frames {v}")))
        .transpose()?
        .unwrap_or(20);
    let passes: usize = flag("--passes")
        .map(|v| v.parse().map_err(|_| format!("bad --passes {v}")))
        .transpose()?
        .unwrap_or(3);
    let json = flag("--json").map(PathBuf::from);
    let photo = flag("--photo")
        .map(PathBuf::from)
        .unwrap_or_else(default_photo);
    match args.first().map(String::as_str) {
        Some("write") => {
            let dir = args
                .get(1)
                .ok_or("usage: frame_pipeline write DIR [--frames N] [--photo PATH]")?;
            write_frames(Path::new(dir), frames, &photo)
        }
        Some("run") => {
            let dir = args
                .get(1)
                .ok_or("usage: frame_pipeline run DIR [--passes P] [--json FILE]")?;
            run(Path::new(dir), passes, json.as_deref())
        }
        None => {
            let dir =
                std::env::temp_dir().join(format!("scipad_frame_pipeline_{}", std::process::id()));
            write_frames(&dir, frames, &photo)?;
            let r = run(&dir, passes, json.as_deref());
            let _ = std::fs::remove_dir_all(&dir);
            r
        }
        Some(other) => Err(format!("unknown command `{other}` (write | run)")),
    }
}

fn default_photo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/data/images/monodepth2_test_image.jpg")
}

// ---------------------------------------------------------------------------------------
// Writing the input frames
// ---------------------------------------------------------------------------------------

/// The base 1242x375 picture: the real photo upscaled, or a procedural street.
fn base_picture(photo: &Path) -> (Rgb8Image, String) {
    match decode_file(photo) {
        Ok(img) => {
            let up = LanczosResizer::new()
                .resize(&img, SRC_W, SRC_H)
                .expect("resize photo");
            (
                up,
                format!(
                    "photo {} ({}x{}) upscaled",
                    photo.display(),
                    img.width,
                    img.height
                ),
            )
        }
        Err(e) => {
            eprintln!("note: {e}; drawing a procedural street scene instead");
            (procedural_street(), "procedural street".to_string())
        }
    }
}

/// Sky gradient, facades with a window grid, asphalt with noise and lane marks.
fn procedural_street() -> Rgb8Image {
    let mut rng = ChaCha8Rng::seed_from_u64(42);
    let mut data = Vec::with_capacity((SRC_W * SRC_H * 3) as usize);
    let horizon = SRC_H * 2 / 5;
    for y in 0..SRC_H {
        for x in 0..SRC_W {
            let n: i32 = rng.random_range(-12..=12);
            let px: [i32; 3] = if y < horizon / 2 {
                let t = (y * 255 / (horizon / 2)) as i32;
                [120 + t / 4, 160 + t / 6, 230 - t / 8]
            } else if y < horizon + SRC_H / 5 {
                let bx = x % 160;
                let by = y % 40;
                let facade = 90 + ((x / 160) * 37 % 80) as i32;
                if (20..140).contains(&bx) && (bx % 30) < 18 && (8..30).contains(&by) {
                    [40 + n, 50 + n, 70 + n]
                } else {
                    [facade + 30 + n, facade + 10 + n, facade + n]
                }
            } else {
                let road = 80 + n * 2;
                let lane = (x as i32 - SRC_W as i32 / 2).abs() < 6 + (y as i32 - 250) / 12
                    && (y / 20) % 2 == 0;
                if lane {
                    [230, 230, 220]
                } else {
                    [road, road, road + 4]
                }
            };
            data.extend(px.iter().map(|v| (*v).clamp(0, 255) as u8));
        }
    }
    Rgb8Image::from_raw(SRC_W, SRC_H, data).unwrap()
}

/// Frame `i`: the base shifted by `3 i` columns (wrapping) plus sensor-like noise.
fn frame(base: &Rgb8Image, i: usize, rng: &mut ChaCha8Rng) -> Rgb8Image {
    let w = base.width as usize;
    let shift = (3 * i) % w;
    let mut data = vec![0u8; base.data.len()];
    for y in 0..base.height as usize {
        for x in 0..w {
            let sx = (x + shift) % w;
            for c in 0..3 {
                // Sum of 4 uniforms in [-2, 2]: roughly Gaussian, sigma ~2.3.
                let n: i32 = (0..4).map(|_| rng.random_range(-2..=2)).sum();
                let v = base.data[(y * w + sx) * 3 + c] as i32 + n;
                data[(y * w + x) * 3 + c] = v.clamp(0, 255) as u8;
            }
        }
    }
    Rgb8Image::from_raw(base.width, base.height, data).unwrap()
}

fn write_frames(dir: &Path, n: usize, photo: &Path) -> Result<(), String> {
    let (base, what) = base_picture(photo);
    let png_dir = dir.join("png");
    let jpg_dir = dir.join("jpg");
    for d in [&png_dir, &jpg_dir] {
        std::fs::create_dir_all(d).map_err(|e| format!("{}: {e}", d.display()))?;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(2026);
    for i in 0..n {
        let img = frame(&base, i, &mut rng);
        let mut png_bytes = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut png_bytes, img.width, img.height);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            let mut w = enc.write_header().map_err(|e| e.to_string())?;
            w.write_image_data(&img.data).map_err(|e| e.to_string())?;
        }
        let mut jpg_bytes = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpg_bytes, 95)
            .encode(
                &img.data,
                img.width,
                img.height,
                image::ExtendedColorType::Rgb8,
            )
            .map_err(|e| e.to_string())?;
        let p = png_dir.join(format!("{i:010}.png"));
        let j = jpg_dir.join(format!("{i:010}.jpg"));
        std::fs::write(&p, &png_bytes).map_err(|e| format!("{}: {e}", p.display()))?;
        std::fs::write(&j, &jpg_bytes).map_err(|e| format!("{}: {e}", j.display()))?;
    }
    let source = dir.join("SOURCE.txt");
    let mut f = std::fs::File::create(&source).map_err(|e| format!("{}: {e}", source.display()))?;
    writeln!(
        f,
        "{n} frames {SRC_W}x{SRC_H} from {what}, per-frame shift + noise; PNG default compression, JPEG q95"
    )
    .map_err(|e| e.to_string())?;
    println!(
        "wrote {n} PNG + {n} JPEG frames ({SRC_W}x{SRC_H}, {what}) to {}",
        dir.display()
    );
    Ok(())
}

// ---------------------------------------------------------------------------------------
// Timing
// ---------------------------------------------------------------------------------------

#[derive(Default, Clone, Copy)]
struct Stages {
    read: Duration,
    decode: Duration,
    resize: Duration,
    augment: Duration,
    to_tensor: Duration,
}

impl Stages {
    fn total(&self) -> Duration {
        self.read + self.decode + self.resize + self.augment + self.to_tensor
    }
}

struct FormatResult {
    name: &'static str,
    frames: usize,
    mean_file_kb: f64,
    wall: Duration,
    stages: Stages,
}

fn list(dir: &Path, ext: &str) -> Result<Vec<PathBuf>, String> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| {
            format!(
                "{}: {e} (run `frame_pipeline write {}` first)",
                dir.display(),
                dir.parent().unwrap_or(dir).display()
            )
        })?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == ext))
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(format!("{}: no .{ext} files", dir.display()));
    }
    Ok(files)
}

/// One pass over `files`; returns per-stage times. `sink` keeps the optimiser honest.
fn pass(
    files: &[PathBuf],
    resizer: &mut LanczosResizer,
    rng: &mut ChaCha8Rng,
    sink: &mut f64,
) -> Result<Stages, String> {
    let config = AugmentConfig::default();
    let mut st = Stages::default();
    let mut chw = vec![0f32; (3 * OUT_W * OUT_H) as usize];
    let mut chw_aug = vec![0f32; (3 * OUT_W * OUT_H) as usize];
    for path in files {
        let t0 = Instant::now();
        let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
        let t1 = Instant::now();
        let img = decode_rgb8(&bytes, path).map_err(|e| e.to_string())?;
        let t2 = Instant::now();
        let resized = resizer
            .resize(&img, OUT_W, OUT_H)
            .map_err(|e| e.to_string())?;
        let t3 = Instant::now();
        let draw = AugmentDraw {
            flip: true,
            jitter: Some(augment::draw_jitter(&config, rng)),
        };
        let plain = if draw.flip {
            resized.flipped_horizontally()
        } else {
            resized
        };
        let aug = augment::apply_jitter(&plain, draw.jitter.as_ref().unwrap());
        let t4 = Instant::now();
        plain.write_chw_f32(&mut chw);
        aug.write_chw_f32(&mut chw_aug);
        let t5 = Instant::now();
        *sink += (chw[chw.len() / 2] + chw_aug[chw_aug.len() / 3]) as f64;
        st.read += t1 - t0;
        st.decode += t2 - t1;
        st.resize += t3 - t2;
        st.augment += t4 - t3;
        st.to_tensor += t5 - t4;
    }
    Ok(st)
}

fn time_format(dir: &Path, name: &'static str, passes: usize) -> Result<FormatResult, String> {
    let files = list(&dir.join(name), name)?;
    let bytes: u64 = files
        .iter()
        .map(|p| std::fs::metadata(p).map(|m| m.len()).unwrap_or(0))
        .sum();
    let mut resizer = LanczosResizer::new();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut sink = 0.0;
    pass(&files, &mut resizer, &mut rng, &mut sink)?; // warm-up: page cache, allocator, code
    let mut stages = Stages::default();
    let start = Instant::now();
    for _ in 0..passes {
        let s = pass(&files, &mut resizer, &mut rng, &mut sink)?;
        stages.read += s.read;
        stages.decode += s.decode;
        stages.resize += s.resize;
        stages.augment += s.augment;
        stages.to_tensor += s.to_tensor;
    }
    let wall = start.elapsed();
    std::hint::black_box(sink);
    Ok(FormatResult {
        name,
        frames: files.len() * passes,
        mean_file_kb: bytes as f64 / files.len() as f64 / 1024.0,
        wall,
        stages,
    })
}

fn ms_per_frame(d: Duration, frames: usize) -> f64 {
    d.as_secs_f64() * 1e3 / frames as f64
}

fn run(dir: &Path, passes: usize, json: Option<&Path>) -> Result<(), String> {
    let passes = passes.max(1);
    let results = [
        time_format(dir, "png", passes)?,
        time_format(dir, "jpg", passes)?,
    ];
    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "unset".into());
    println!("scipad frame pipeline (Rust), 1 thread (RAYON_NUM_THREADS={threads}), {SRC_W}x{SRC_H} -> {OUT_W}x{OUT_H}, {passes} timed passes");
    println!(
        "| format | frames | file KB | frames/s | ms/frame | read | decode | resize | augment | to_tensor |"
    );
    println!("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |");
    let mut entries = serde_json::Map::new();
    for r in &results {
        let fps = r.frames as f64 / r.wall.as_secs_f64();
        let s = &r.stages;
        println!(
            "| {} | {} | {:.0} | {:.1} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} |",
            r.name,
            r.frames,
            r.mean_file_kb,
            fps,
            ms_per_frame(r.wall, r.frames),
            ms_per_frame(s.read, r.frames),
            ms_per_frame(s.decode, r.frames),
            ms_per_frame(s.resize, r.frames),
            ms_per_frame(s.augment, r.frames),
            ms_per_frame(s.to_tensor, r.frames),
        );
        entries.insert(
            r.name.to_string(),
            serde_json::json!({
                "frames": r.frames,
                "mean_file_kb": r.mean_file_kb,
                "seconds": r.wall.as_secs_f64(),
                "frames_per_s": fps,
                "ms_per_frame": {
                    "total": ms_per_frame(s.total(), r.frames),
                    "read": ms_per_frame(s.read, r.frames),
                    "decode": ms_per_frame(s.decode, r.frames),
                    "resize": ms_per_frame(s.resize, r.frames),
                    "augment": ms_per_frame(s.augment, r.frames),
                    "to_tensor": ms_per_frame(s.to_tensor, r.frames),
                },
            }),
        );
    }
    if let Some(path) = json {
        let doc = serde_json::json!({
            "impl": "rust (scipad-data)",
            "threads": 1,
            "src": [SRC_H, SRC_W],
            "dst": [OUT_H, OUT_W],
            "passes": passes,
            "formats": entries,
        });
        let text = serde_json::to_string_pretty(&doc).map_err(|e| e.to_string())?;
        std::fs::write(path, text + "\n").map_err(|e| format!("{}: {e}", path.display()))?;
        println!("wrote {}", path.display());
    }
    Ok(())
}
