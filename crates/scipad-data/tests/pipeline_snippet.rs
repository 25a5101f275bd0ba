//! `SnippetLoader` over an in-memory dataset: determinism, flip (pixels and principal
//! point), jitter only on `frames_aug`, K scaling, CHW conversion and errors.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Arc;

use scipad_data::dataset::{
    Dataset, DatasetKind, FrameRef, NormalisedIntrinsics, Side, SnippetRef,
};
use scipad_data::decode::Rgb8Image;
use scipad_data::resize::resize_lanczos3;
use scipad_data::snippet::{scaled_k, SnippetLoader, SnippetOptions};
use scipad_data::{DataError, Result};

/// Frames of `W0 x H0` in memory, one snippet per target frame 1..n-1 with offsets
/// `[0, -1, 1]`.
struct MemoryDataset {
    files: HashMap<String, Vec<u8>>,
    snippets: Vec<SnippetRef>,
}

const W0: u32 = 96;
const H0: u32 = 40;

fn frame_image(n: u32) -> Rgb8Image {
    // Left-right asymmetric content (a ramp plus a frame-dependent hash), so a flip shows.
    let mut data = Vec::new();
    for y in 0..H0 {
        for x in 0..W0 {
            let hash = (x * 31 + y * 17 + n * 101).wrapping_mul(2_654_435_761u32) >> 24;
            data.extend_from_slice(&[(x * 255 / W0) as u8, hash as u8, (y * 6 + n * 20) as u8]);
        }
    }
    Rgb8Image::from_raw(W0, H0, data).unwrap()
}

fn encode_png(img: &Rgb8Image) -> Vec<u8> {
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, img.width, img.height);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        enc.write_header()
            .unwrap()
            .write_image_data(&img.data)
            .unwrap();
    }
    out
}

impl MemoryDataset {
    fn new(n_frames: u32, intrinsics: NormalisedIntrinsics) -> Self {
        let mut files = HashMap::new();
        for n in 0..n_frames {
            files.insert(format!("drive/{n:010}.png"), encode_png(&frame_image(n)));
        }
        let snippets = (1..n_frames - 1)
            .map(|t| SnippetRef {
                id: format!("drive {t} l"),
                frames: [0, -1, 1]
                    .iter()
                    .map(|&o| FrameRef {
                        offset: o,
                        key: format!("drive/{:010}.png", t as i32 + o),
                    })
                    .collect(),
                intrinsics,
                side: Side::Left,
            })
            .collect();
        MemoryDataset { files, snippets }
    }
}

impl Dataset for MemoryDataset {
    fn len(&self) -> usize {
        self.snippets.len()
    }
    fn snippet(&self, index: usize) -> Result<SnippetRef> {
        self.snippets
            .get(index)
            .cloned()
            .ok_or_else(|| DataError::Invalid(format!("index {index}")))
    }
    fn read(&self, key: &str) -> Result<Vec<u8>> {
        self.files.get(key).cloned().ok_or_else(|| {
            DataError::io(
                key,
                std::io::Error::new(std::io::ErrorKind::NotFound, "no such frame"),
            )
        })
    }
    fn describe(&self) -> String {
        format!("memory dataset, {} snippets", self.snippets.len())
    }
    fn skipped(&self) -> usize {
        0
    }
    fn kind(&self) -> DatasetKind {
        DatasetKind::OwnFrames
    }
}

const H: u32 = 16;
const W: u32 = 48;

fn loader(augment: bool, seed: u64) -> SnippetLoader {
    let ds = Arc::new(MemoryDataset::new(40, NormalisedIntrinsics::MONODEPTH2));
    SnippetLoader::new(
        ds,
        SnippetOptions {
            height: H,
            width: W,
            augment,
            seed,
        },
    )
    .unwrap()
}

#[test]
fn same_seed_and_index_give_identical_bytes() {
    let a = loader(true, 11);
    let b = loader(true, 11);
    for i in [0usize, 5, 17] {
        assert_eq!(a.load(i).unwrap(), b.load(i).unwrap());
    }
    // Loading order does not matter.
    let s5 = a.load(5).unwrap();
    let _ = a.load(30).unwrap();
    assert_eq!(a.load(5).unwrap(), s5);
}

#[test]
fn different_indices_and_seeds_give_different_draws() {
    let l = loader(true, 11);
    let draws: Vec<_> = (0..38).map(|i| l.draw(i)).collect();
    assert!(draws.iter().any(|d| d.flip) && draws.iter().any(|d| !d.flip));
    assert!(draws.iter().any(|d| d.jitter.is_some()) && draws.iter().any(|d| d.jitter.is_none()));
    let jitters: Vec<_> = draws.iter().filter_map(|d| d.jitter).collect();
    for pair in jitters.windows(2) {
        assert_ne!(pair[0], pair[1], "each index draws its own factors");
    }
    let other = loader(true, 12);
    assert_ne!(draws, (0..38).map(|i| other.draw(i)).collect::<Vec<_>>());
}

#[test]
fn plain_sample_is_the_resized_frames_with_scaled_k() {
    let l = loader(false, 0);
    let s = l.load(3).unwrap(); // target frame 4
    assert_eq!(s.id, "drive 4 l");
    assert_eq!(s.offsets, vec![0, -1, 1]);
    assert!(!s.flipped && s.jitter.is_none());
    for (f, n) in s.frames.iter().zip([4u32, 3, 5]) {
        assert_eq!(f, &resize_lanczos3(&frame_image(n), W, H).unwrap());
    }
    assert_eq!(s.frames, s.frames_aug);
    // fx*W, fy*H, cx*W, cy*H in Monodepth2's 4x4 layout.
    let k = s.k;
    assert!((k[0][0] - 0.58 * 48.0).abs() < 1e-5);
    assert!((k[1][1] - 1.92 * 16.0).abs() < 1e-5);
    assert_eq!((k[0][2], k[1][2]), (24.0, 8.0));
    assert_eq!(k[2], [0.0, 0.0, 1.0, 0.0]);
    assert_eq!(k[3], [0.0, 0.0, 0.0, 1.0]);
    assert_eq!((k[0][1], k[0][3], k[1][0], k[1][3]), (0.0, 0.0, 0.0, 0.0));
}

#[test]
fn flip_mirrors_pixels_and_moves_cx() {
    let intr = NormalisedIntrinsics {
        fx: 0.6,
        fy: 1.9,
        cx: 0.3,
        cy: 0.45,
    };
    let ds = Arc::new(MemoryDataset::new(40, intr));
    let plain = SnippetLoader::new(
        ds.clone(),
        SnippetOptions {
            height: H,
            width: W,
            augment: false,
            seed: 1,
        },
    )
    .unwrap();
    let aug = SnippetLoader::new(
        ds,
        SnippetOptions {
            height: H,
            width: W,
            augment: true,
            seed: 1,
        },
    )
    .unwrap();
    let i = (0..38)
        .find(|&i| aug.draw(i).flip)
        .expect("some sample is flipped");
    let (p, f) = (plain.load(i).unwrap(), aug.load(i).unwrap());
    assert!(f.flipped);
    for (pf, ff) in p.frames.iter().zip(&f.frames) {
        for y in 0..H {
            for x in 0..W {
                assert_eq!(ff.pixel(x, y), pf.pixel(W - 1 - x, y));
            }
        }
    }
    // cx' = W - 1 - cx (the mirror of column x is W - 1 - x); fx, fy, cy unchanged.
    assert!((p.k[0][2] - 0.3 * 48.0).abs() < 1e-5);
    assert!((f.k[0][2] - (48.0 - 1.0 - 0.3 * 48.0)).abs() < 1e-5);
    assert_eq!(
        (f.k[0][0], f.k[1][1], f.k[1][2]),
        (p.k[0][0], p.k[1][1], p.k[1][2])
    );
    assert_eq!(scaled_k(&intr, W, H, true), f.k);
}

#[test]
fn jitter_changes_only_frames_aug_with_one_draw_for_all_frames() {
    let aug = loader(true, 5);
    let plain = loader(false, 5);
    let i = (0..38)
        .find(|&i| {
            let d = aug.draw(i);
            d.jitter.is_some() && !d.flip
        })
        .unwrap();
    let s = aug.load(i).unwrap();
    let p = plain.load(i).unwrap();
    assert_eq!(s.frames, p.frames, "the loss frames carry no colour jitter");
    assert_ne!(s.frames_aug, s.frames);
    let params = s.jitter.unwrap();
    for (plain_f, aug_f) in s.frames.iter().zip(&s.frames_aug) {
        assert_eq!(aug_f, &scipad_data::augment::apply_jitter(plain_f, &params));
    }
}

#[test]
fn chw_f32_is_planar_and_in_unit_range() {
    let s = loader(true, 2).load(7).unwrap();
    let chw = s.to_chw_f32();
    assert_eq!(chw.shape, [3, 3, H as usize, W as usize]);
    assert_eq!(chw.frames.len(), 3 * 3 * (H * W) as usize);
    let plane = (H * W) as usize;
    for (fi, f) in s.frames_aug.iter().enumerate() {
        for (x, y) in [(0u32, 0u32), (5, 3), (W - 1, H - 1)] {
            let px = f.pixel(x, y);
            for c in 0..3 {
                let v = chw.frames_aug[fi * 3 * plane + c * plane + (y * W + x) as usize];
                assert_eq!(v, px[c] as f32 / 255.0);
            }
        }
    }
    assert!(chw.frames.iter().all(|v| (0.0..=1.0).contains(v)));
}

#[test]
fn unreadable_frame_and_bad_index_are_errors() {
    let mut ds = MemoryDataset::new(10, NormalisedIntrinsics::MONODEPTH2);
    ds.files.insert(
        "drive/0000000003.png".into(),
        b"\x89PNG\r\n\x1a\ntruncated".to_vec(),
    );
    ds.files.remove("drive/0000000006.png");
    let l = SnippetLoader::new(
        Arc::new(ds),
        SnippetOptions {
            height: H,
            width: W,
            augment: true,
            seed: 0,
        },
    )
    .unwrap();
    // Snippet 1 = target 2, neighbours 1 and 3: frame 3 is corrupt.
    match l.load(1).unwrap_err() {
        DataError::Image { path, .. } => assert_eq!(path, PathBuf::from("drive/0000000003.png")),
        e => panic!("expected an image error, got {e:?}"),
    }
    // Snippet 4 = target 5 needs frame 6, which is missing.
    let err = l.load(4).unwrap_err();
    assert!(err.to_string().contains("drive/0000000006.png"), "{err}");
    assert!(l.load(100).is_err());
    assert!(SnippetLoader::new(
        Arc::new(MemoryDataset::new(4, NormalisedIntrinsics::MONODEPTH2)),
        SnippetOptions {
            height: 0,
            width: W,
            augment: false,
            seed: 0
        }
    )
    .is_err());
}
