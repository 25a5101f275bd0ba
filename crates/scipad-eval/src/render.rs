//! Pictures of evaluation results, without burn: colour-mapped disparity (Monodepth2's
//! `test_simple.py` look), abs-rel error maps, PNG files and a top-down trajectory plot as
//! hand-written SVG.
//!
//! - [`colorize_disparity`]: `vmin = min`, `vmax = 95th percentile` (NumPy's linear
//!   percentile), matplotlib's `Normalize` + `magma` lookup as `ScalarMappable.to_rgba` does
//!   it (`x·256` truncated, values at or above 1 take the last entry, below 0 the first,
//!   non-finite values black), then `(rgba·255).astype(uint8)`: [`MAGMA`] already holds
//!   those bytes.
//! - [`error_map`]: per-pixel `|pred − gt| / gt` on the evaluated pixels, coloured with the
//!   KITTI devkit's error palette (see [`ERROR_BINS`]); pixels outside the mask are black.
//! - [`write_png`]: 8-bit RGB PNG through the `image` crate.
//! - [`trajectory_svg`]: the x–z plane seen from above (x right, z forward = up), equal
//!   scale on both axes, ticks in metres, ground truth and prediction as two polylines, a
//!   legend.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use crate::depth::DepthImage;
use crate::odometry::Pose;

/// Why a picture could not be written.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error("cannot write {}: {message}", path.display())]
    Write { path: PathBuf, message: String },
    #[error("{0}")]
    Invalid(String),
}

/// An 8-bit RGB picture, row-major HWC (`(y·width + x)·3 + c`), row 0 at the top.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RgbImage {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

impl RgbImage {
    /// The pixel in column `x`, row `y`.
    pub fn pixel(&self, x: usize, y: usize) -> [u8; 3] {
        let i = (y * self.width + x) * 3;
        [self.data[i], self.data[i + 1], self.data[i + 2]]
    }
}

/// matplotlib's `magma` as the bytes `ScalarMappable.to_rgba` yields for each of its 256
/// entries. Generated with matplotlib 3.11.2:
/// `(matplotlib.colormaps['magma'](np.arange(256))[:, :3] * 255).astype(np.uint8)`.
#[rustfmt::skip]
pub const MAGMA: [[u8; 3]; 256] = [
    [0, 0, 3], [0, 0, 4], [0, 0, 6], [1, 0, 7],
    [1, 1, 9], [1, 1, 11], [2, 2, 13], [2, 2, 15],
    [3, 3, 17], [4, 3, 19], [4, 4, 21], [5, 4, 23],
    [6, 5, 25], [7, 5, 27], [8, 6, 29], [9, 7, 31],
    [10, 7, 34], [11, 8, 36], [12, 9, 38], [13, 10, 40],
    [14, 10, 42], [15, 11, 44], [16, 12, 47], [17, 12, 49],
    [18, 13, 51], [20, 13, 53], [21, 14, 56], [22, 14, 58],
    [23, 15, 60], [24, 15, 63], [26, 16, 65], [27, 16, 68],
    [28, 16, 70], [30, 16, 73], [31, 17, 75], [32, 17, 77],
    [34, 17, 80], [35, 17, 82], [37, 17, 85], [38, 17, 87],
    [40, 17, 89], [42, 17, 92], [43, 17, 94], [45, 16, 96],
    [47, 16, 98], [48, 16, 101], [50, 16, 103], [52, 16, 104],
    [53, 15, 106], [55, 15, 108], [57, 15, 110], [59, 15, 111],
    [60, 15, 113], [62, 15, 114], [64, 15, 115], [66, 15, 116],
    [67, 15, 117], [69, 15, 118], [71, 15, 119], [72, 16, 120],
    [74, 16, 121], [75, 16, 121], [77, 17, 122], [79, 17, 123],
    [80, 18, 123], [82, 18, 124], [83, 19, 124], [85, 19, 125],
    [87, 20, 125], [88, 21, 126], [90, 21, 126], [91, 22, 126],
    [93, 23, 126], [94, 23, 127], [96, 24, 127], [97, 24, 127],
    [99, 25, 127], [101, 26, 128], [102, 26, 128], [104, 27, 128],
    [105, 28, 128], [107, 28, 128], [108, 29, 128], [110, 30, 129],
    [111, 30, 129], [113, 31, 129], [115, 31, 129], [116, 32, 129],
    [118, 33, 129], [119, 33, 129], [121, 34, 129], [122, 34, 129],
    [124, 35, 129], [126, 36, 129], [127, 36, 129], [129, 37, 129],
    [130, 37, 129], [132, 38, 129], [133, 38, 129], [135, 39, 129],
    [137, 40, 129], [138, 40, 129], [140, 41, 128], [141, 41, 128],
    [143, 42, 128], [145, 42, 128], [146, 43, 128], [148, 43, 128],
    [149, 44, 128], [151, 44, 127], [153, 45, 127], [154, 45, 127],
    [156, 46, 127], [158, 46, 126], [159, 47, 126], [161, 47, 126],
    [163, 48, 126], [164, 48, 125], [166, 49, 125], [167, 49, 125],
    [169, 50, 124], [171, 51, 124], [172, 51, 123], [174, 52, 123],
    [176, 52, 123], [177, 53, 122], [179, 53, 122], [181, 54, 121],
    [182, 54, 121], [184, 55, 120], [185, 55, 120], [187, 56, 119],
    [189, 57, 119], [190, 57, 118], [192, 58, 117], [194, 58, 117],
    [195, 59, 116], [197, 60, 116], [198, 60, 115], [200, 61, 114],
    [202, 62, 114], [203, 62, 113], [205, 63, 112], [206, 64, 112],
    [208, 65, 111], [209, 66, 110], [211, 66, 109], [212, 67, 109],
    [214, 68, 108], [215, 69, 107], [217, 70, 106], [218, 71, 105],
    [220, 72, 105], [221, 73, 104], [222, 74, 103], [224, 75, 102],
    [225, 76, 102], [226, 77, 101], [228, 78, 100], [229, 80, 99],
    [230, 81, 98], [231, 82, 98], [232, 84, 97], [234, 85, 96],
    [235, 86, 96], [236, 88, 95], [237, 89, 95], [238, 91, 94],
    [238, 93, 93], [239, 94, 93], [240, 96, 93], [241, 97, 92],
    [242, 99, 92], [243, 101, 92], [243, 103, 91], [244, 104, 91],
    [245, 106, 91], [245, 108, 91], [246, 110, 91], [246, 112, 91],
    [247, 113, 91], [247, 115, 92], [248, 117, 92], [248, 119, 92],
    [249, 121, 92], [249, 123, 93], [249, 125, 93], [250, 127, 94],
    [250, 128, 94], [250, 130, 95], [251, 132, 96], [251, 134, 96],
    [251, 136, 97], [251, 138, 98], [252, 140, 99], [252, 142, 99],
    [252, 144, 100], [252, 146, 101], [252, 147, 102], [253, 149, 103],
    [253, 151, 104], [253, 153, 105], [253, 155, 106], [253, 157, 107],
    [253, 159, 108], [253, 161, 110], [253, 162, 111], [253, 164, 112],
    [254, 166, 113], [254, 168, 115], [254, 170, 116], [254, 172, 117],
    [254, 174, 118], [254, 175, 120], [254, 177, 121], [254, 179, 123],
    [254, 181, 124], [254, 183, 125], [254, 185, 127], [254, 187, 128],
    [254, 188, 130], [254, 190, 131], [254, 192, 133], [254, 194, 134],
    [254, 196, 136], [254, 198, 137], [254, 199, 139], [254, 201, 141],
    [254, 203, 142], [253, 205, 144], [253, 207, 146], [253, 209, 147],
    [253, 210, 149], [253, 212, 151], [253, 214, 152], [253, 216, 154],
    [253, 218, 156], [253, 220, 157], [253, 221, 159], [253, 223, 161],
    [253, 225, 163], [252, 227, 165], [252, 229, 166], [252, 230, 168],
    [252, 232, 170], [252, 234, 172], [252, 236, 174], [252, 238, 176],
    [252, 240, 177], [252, 241, 179], [252, 243, 181], [252, 245, 183],
    [251, 247, 185], [251, 249, 187], [251, 250, 189], [251, 252, 191],
];

/// NumPy's `np.percentile(values, q)` (the default `linear` method) over the finite values;
/// `None` when there is none.
pub fn percentile(values: &[f32], q: f64) -> Option<f32> {
    let mut v: Vec<f32> = values.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f32::total_cmp);
    let pos = q.clamp(0.0, 100.0) / 100.0 * (v.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = (lo + 1).min(v.len() - 1);
    let t = pos - lo as f64;
    Some((v[lo] as f64 + (v[hi] as f64 - v[lo] as f64) * t) as f32)
}

/// The magma colour of `value` normalised to `[vmin, vmax]` as matplotlib does it in
/// `float32`: `x = (value − vmin) / (vmax − vmin)` (0 when `vmin == vmax`), index
/// `⌊x·256⌋` clamped to 0..=255; non-finite values black (matplotlib's "bad" colour,
/// transparent black, written as RGB).
pub fn magma(value: f32, vmin: f32, vmax: f32) -> [u8; 3] {
    if !value.is_finite() {
        return [0, 0, 0];
    }
    let x = if vmax == vmin {
        0.0
    } else {
        (value - vmin) / (vmax - vmin)
    };
    let i = x * 256.0;
    let i = if i < 0.0 {
        0
    } else if i >= 255.0 {
        255
    } else {
        i as usize
    };
    MAGMA[i]
}

/// A disparity map coloured as Monodepth2's `test_simple.py` does: `vmin` = its minimum,
/// `vmax` = its 95th percentile, magma. Only finite values set the range.
pub fn colorize_disparity(disp: &DepthImage) -> RgbImage {
    let vmax = percentile(&disp.data, 95.0).unwrap_or(1.0);
    let vmin = disp
        .data
        .iter()
        .copied()
        .filter(|v| v.is_finite())
        .fold(f32::INFINITY, f32::min);
    let vmin = if vmin.is_finite() { vmin } else { 0.0 };
    colorize_with_range(disp, vmin, vmax)
}

/// [`colorize_disparity`] with a fixed range (to colour several maps alike).
pub fn colorize_with_range(disp: &DepthImage, vmin: f32, vmax: f32) -> RgbImage {
    let data = disp
        .data
        .iter()
        .flat_map(|&v| magma(v, vmin, vmax))
        .collect();
    RgbImage {
        width: disp.width,
        height: disp.height,
        data,
    }
}

/// The error palette of the KITTI devkit's `errorImage` (`io_disp.h`, ColorBrewer RdYlBu):
/// `(upper bound of abs-rel / 0.05, colour)`. The bins double from 1/16 of 5 % upwards, so a
/// pixel is blue below 5 % abs-rel and turns yellow, orange and red as the error doubles:
///
/// | abs rel       | colour             |
/// |---------------|--------------------|
/// | < 0.3125 %    | dark blue 49,54,149|
/// | < 0.625 %     | 69,117,180         |
/// | < 1.25 %      | 116,173,209        |
/// | < 2.5 %       | 171,217,233        |
/// | < 5 %         | pale 224,243,248   |
/// | < 10 %        | yellow 254,224,144 |
/// | < 20 %        | 253,174,97         |
/// | < 40 %        | 244,109,67         |
/// | < 80 %        | 215,48,39          |
/// | ≥ 80 %        | dark red 165,0,38  |
pub const ERROR_BINS: [(f32, [u8; 3]); 10] = [
    (0.0625, [49, 54, 149]),
    (0.125, [69, 117, 180]),
    (0.25, [116, 173, 209]),
    (0.5, [171, 217, 233]),
    (1.0, [224, 243, 248]),
    (2.0, [254, 224, 144]),
    (4.0, [253, 174, 97]),
    (8.0, [244, 109, 67]),
    (16.0, [215, 48, 39]),
    (f32::INFINITY, [165, 0, 38]),
];

/// The abs-rel error that [`ERROR_BINS`] normalises by (5 %).
pub const ERROR_UNIT: f32 = 0.05;

/// The colour of one abs-rel error (see [`ERROR_BINS`]); non-finite errors dark red.
pub fn error_colour(abs_rel: f32) -> [u8; 3] {
    let x = abs_rel / ERROR_UNIT;
    ERROR_BINS
        .iter()
        .find(|(hi, _)| x < *hi)
        .map_or(ERROR_BINS[9].1, |(_, c)| *c)
}

/// `|pred − gt| / gt` coloured per pixel where `mask` is true (see [`ERROR_BINS`]), black
/// elsewhere. `pred_depth`, `gt` and `mask` have one size (the ground truth's).
///
/// # Errors
/// Sizes that differ.
pub fn error_map(
    pred_depth: &DepthImage,
    gt: &DepthImage,
    mask: &[bool],
) -> Result<RgbImage, RenderError> {
    let n = gt.height * gt.width;
    if (pred_depth.height, pred_depth.width) != (gt.height, gt.width)
        || pred_depth.data.len() != n
        || gt.data.len() != n
        || mask.len() != n
    {
        return Err(RenderError::Invalid(format!(
            "error map: prediction {}x{}, ground truth {}x{} and mask of {} pixels differ",
            pred_depth.height,
            pred_depth.width,
            gt.height,
            gt.width,
            mask.len()
        )));
    }
    let data = (0..n)
        .flat_map(|i| {
            if mask[i] {
                let g = gt.data[i];
                error_colour((pred_depth.data[i] - g).abs() / g)
            } else {
                [0, 0, 0]
            }
        })
        .collect();
    Ok(RgbImage {
        width: gt.width,
        height: gt.height,
        data,
    })
}

/// Writes an 8-bit RGB PNG.
pub fn write_png(path: impl AsRef<Path>, image: &RgbImage) -> Result<(), RenderError> {
    let path = path.as_ref();
    let fail = |message: String| RenderError::Write {
        path: path.to_path_buf(),
        message,
    };
    if image.data.len() != image.width * image.height * 3 || image.width == 0 || image.height == 0 {
        return Err(fail(format!(
            "{}x{} picture with {} bytes",
            image.width,
            image.height,
            image.data.len()
        )));
    }
    image::save_buffer_with_format(
        path,
        &image.data,
        image.width as u32,
        image.height as u32,
        image::ExtendedColorType::Rgb8,
        image::ImageFormat::Png,
    )
    .map_err(|e| fail(e.to_string()))
}

/// Colours of the two trajectories in [`trajectory_svg`].
pub const GT_COLOUR: &str = "#222222";
pub const PRED_COLOUR: &str = "#d62728";

/// A tick step of 1, 2 or 5 × 10ⁿ giving about `target` intervals over `span`.
fn nice_step(span: f64, target: f64) -> f64 {
    let raw = (span / target).max(1e-9);
    let mag = 10f64.powf(raw.log10().floor());
    let f = raw / mag;
    let nice = if f <= 1.0 {
        1.0
    } else if f <= 2.0 {
        2.0
    } else if f <= 5.0 {
        5.0
    } else {
        10.0
    };
    nice * mag
}

fn fmt_tick(v: f64, step: f64) -> String {
    let decimals = if step >= 1.0 {
        0
    } else {
        (-step.log10().floor()) as usize
    };
    let s = format!("{v:.decimals$}");
    if s.trim_start_matches('-')
        .chars()
        .all(|c| c == '0' || c == '.')
    {
        "0".into()
    } else {
        s
    }
}

/// A top-down plot of two trajectories (camera-to-world poses; KITTI's camera frame: x right,
/// y down, z forward): positions `(x, z)`, x to the right and z upwards, one scale for both
/// axes, ticks and labels in metres, the ground truth in [`GT_COLOUR`], the prediction in
/// [`PRED_COLOUR`], start marked by a circle, and a legend. Align the prediction first
/// (e.g. [`crate::odometry::apply_alignment`]) for a meaningful picture.
pub fn trajectory_svg(gt: &[Pose], pred: &[Pose]) -> String {
    const W: f64 = 560.0;
    const H: f64 = 480.0;
    const M_LEFT: f64 = 64.0;
    const M_RIGHT: f64 = 16.0;
    const M_TOP: f64 = 40.0;
    const M_BOTTOM: f64 = 48.0;
    let pts = |p: &[Pose]| -> Vec<(f64, f64)> {
        p.iter()
            .map(|q| (q.translation[0], q.translation[2]))
            .filter(|(x, z)| x.is_finite() && z.is_finite())
            .collect()
    };
    let (g, p) = (pts(gt), pts(pred));
    let all: Vec<&(f64, f64)> = g.iter().chain(&p).collect();
    let (mut x0, mut x1, mut z0, mut z1) = all.iter().fold(
        (
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        ),
        |(a, b, c, d), (x, z)| (a.min(*x), b.max(*x), c.min(*z), d.max(*z)),
    );
    if all.is_empty() {
        (x0, x1, z0, z1) = (-1.0, 1.0, -1.0, 1.0);
    }
    // One scale for both axes: widen the narrower range around its centre.
    let (pw, ph) = (W - M_LEFT - M_RIGHT, H - M_TOP - M_BOTTOM);
    let span = ((x1 - x0) / pw).max((z1 - z0) / ph).max(1e-3 / pw.min(ph)) * 1.1;
    let (cx, cz) = ((x0 + x1) / 2.0, (z0 + z1) / 2.0);
    (x0, x1) = (cx - span * pw / 2.0, cx + span * pw / 2.0);
    (z0, z1) = (cz - span * ph / 2.0, cz + span * ph / 2.0);
    let sx = |x: f64| M_LEFT + (x - x0) / span;
    let sz = |z: f64| M_TOP + (z1 - z) / span;

    let mut s = String::new();
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" viewBox="0 0 {W} {H}" font-family="sans-serif" font-size="12">"#
    );
    let _ = writeln!(
        s,
        r#"<rect x="0" y="0" width="{W}" height="{H}" fill="white"/>"#
    );
    let _ = writeln!(
        s,
        r##"<rect x="{M_LEFT}" y="{M_TOP}" width="{pw}" height="{ph}" fill="none" stroke="#888888"/>"##
    );
    // Ticks and grid.
    let step = nice_step((x1 - x0).max(z1 - z0), 6.0);
    let _ = writeln!(s, r##"<g stroke="#e0e0e0" stroke-width="1">"##);
    let mut labels = String::new();
    let mut t = (x0 / step).ceil() * step;
    while t <= x1 {
        let px = sx(t);
        let _ = writeln!(
            s,
            r#"<line x1="{px:.2}" y1="{M_TOP}" x2="{px:.2}" y2="{:.2}"/>"#,
            M_TOP + ph
        );
        let _ = writeln!(
            labels,
            r#"<text x="{px:.2}" y="{:.2}" text-anchor="middle">{}</text>"#,
            M_TOP + ph + 16.0,
            fmt_tick(t, step)
        );
        t += step;
    }
    let mut t = (z0 / step).ceil() * step;
    while t <= z1 {
        let py = sz(t);
        let _ = writeln!(
            s,
            r#"<line x1="{M_LEFT}" y1="{py:.2}" x2="{:.2}" y2="{py:.2}"/>"#,
            M_LEFT + pw
        );
        let _ = writeln!(
            labels,
            r#"<text x="{:.2}" y="{:.2}" text-anchor="end">{}</text>"#,
            M_LEFT - 6.0,
            py + 4.0,
            fmt_tick(t, step)
        );
        t += step;
    }
    s.push_str("</g>\n");
    s.push_str(&labels);
    let _ = writeln!(
        s,
        r#"<text x="{:.2}" y="{:.2}" text-anchor="middle">x (m)</text>"#,
        M_LEFT + pw / 2.0,
        H - 10.0
    );
    let _ = writeln!(
        s,
        r#"<text x="16" y="{:.2}" text-anchor="middle" transform="rotate(-90 16 {:.2})">z (m)</text>"#,
        M_TOP + ph / 2.0,
        M_TOP + ph / 2.0
    );
    for (class, colour, width, points) in
        [("gt", GT_COLOUR, 2.0, &g), ("pred", PRED_COLOUR, 1.5, &p)]
    {
        let coords: Vec<String> = points
            .iter()
            .map(|(x, z)| format!("{:.2},{:.2}", sx(*x), sz(*z)))
            .collect();
        let _ = writeln!(
            s,
            r#"<polyline class="{class}" fill="none" stroke="{colour}" stroke-width="{width}" stroke-linejoin="round" points="{}"/>"#,
            coords.join(" ")
        );
        if let Some((x, z)) = points.first() {
            let _ = writeln!(
                s,
                r#"<circle cx="{:.2}" cy="{:.2}" r="4" fill="{colour}"/>"#,
                sx(*x),
                sz(*z)
            );
        }
    }
    // Legend, top left inside the plot.
    let (lx, ly) = (M_LEFT + 10.0, M_TOP + 10.0);
    let _ = writeln!(
        s,
        r##"<rect x="{lx}" y="{ly}" width="120" height="44" fill="white" fill-opacity="0.85" stroke="#888888"/>"##
    );
    for (i, (name, colour)) in [("ground truth", GT_COLOUR), ("prediction", PRED_COLOUR)]
        .iter()
        .enumerate()
    {
        let y = ly + 14.0 + 18.0 * i as f64;
        let _ = writeln!(
            s,
            r#"<line x1="{:.2}" y1="{y:.2}" x2="{:.2}" y2="{y:.2}" stroke="{colour}" stroke-width="2"/><text x="{:.2}" y="{:.2}">{name}</text>"#,
            lx + 8.0,
            lx + 32.0,
            lx + 40.0,
            y + 4.0
        );
    }
    let _ = writeln!(
        s,
        r#"<text x="{:.2}" y="24" text-anchor="middle">trajectory, top view (x–z)</text>"#,
        W / 2.0
    );
    s.push_str("</svg>\n");
    s
}
