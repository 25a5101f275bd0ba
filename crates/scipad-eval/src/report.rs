//! One evaluation as a report: `report.html` (self-contained, relative image links, no
//! JavaScript) and `report.md` with the same content, the pictures beside them.
//!
//! - Depth: Monodepth2's table (`abs_rel | sq_rel | rmse | rmse_log | a1 | a2 | a3`, Make3D:
//!   `abs_rel | sq_rel | rmse | log10 | rmse_log10`), 3 decimals as its script prints them,
//!   then for each sample the input, the colour-mapped prediction ([`colorize_disparity`],
//!   resized to the input's size) and the abs-rel error map ([`error_map`]) on the pixels the
//!   protocol scores, with the prediction scaled as the protocol scales it (per-image median
//!   ratio, then clamped to the depth range).
//! - Odometry: per sequence `e_t`, `e_r`, ATE, RPE (4 decimals, as the CLI table), and the
//!   trajectory plotted over the ground truth ([`trajectory_svg`]) after the report's
//!   alignment (kitti-odom-eval plots the aligned prediction too).
//!
//! Files: `report.html`, `report.md`, `report_depth_NN_{input,pred,error}.png`,
//! `report_traj_<sequence>.svg`.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use crate::depth::{DepthImage, MAX_EVAL_DEPTH, MIN_EVAL_DEPTH};
use crate::odometry::{apply_alignment, fit_alignment, rebase_to_first, OdometryReport, Pose};
use crate::protocol::{
    eigen_crop, DepthMetrics, DepthReport, EvalOptions, Protocol, MAKE3D_MAX_DEPTH,
};
use crate::render::{
    colorize_disparity, error_map, trajectory_svg, write_png, RenderError, RgbImage, ERROR_BINS,
    ERROR_UNIT, GT_COLOUR, PRED_COLOUR,
};
use crate::resize::{resize_linear, resize_nearest};

/// Everything a report shows.
#[derive(Debug, Clone, Default)]
pub struct ReportInputs {
    pub title: String,
    /// `(name, value)` lines under the title (checkpoint, data, split, backend, …).
    pub header: Vec<(String, String)>,
    pub notes: Vec<String>,
    pub depth: Option<DepthSection>,
    pub odometry: Vec<OdometrySection>,
}

/// A scored depth split and a few of its images.
#[derive(Debug, Clone)]
pub struct DepthSection {
    pub report: DepthReport,
    pub samples: Vec<DepthSample>,
}

/// One image of the split: the input, the predicted scaled disparity and the ground truth.
#[derive(Debug, Clone)]
pub struct DepthSample {
    /// A caption (the split line).
    pub name: String,
    /// The image's index in the split (into [`DepthReport::per_image`]).
    pub index: usize,
    /// The input picture, at its native size.
    pub image: RgbImage,
    /// Scaled disparity at any size (the network's).
    pub pred_disp: DepthImage,
    /// Ground-truth depth in metres (0 = none).
    pub gt: DepthImage,
}

/// One sequence's odometry scores and, when available, both trajectories.
#[derive(Debug, Clone)]
pub struct OdometrySection {
    pub sequence: String,
    pub report: OdometryReport,
    /// `(ground truth, prediction)`, frame for frame, as given (the plot aligns them).
    pub trajectories: Option<(Vec<Pose>, Vec<Pose>)>,
}

/// The prediction as the protocol scores it and the pixels it scores, both at the ground
/// truth's size: disparity resized (linear; Make3D: nearest, on depth), inverted, times
/// `pred_depth_scale_factor` and `ratio` (the per-image median ratio when median scaling is
/// on), clamped to the protocol's range.
pub fn scored_depth(
    pred_disp: &DepthImage,
    gt: &DepthImage,
    opts: &EvalOptions,
    ratio: Option<f64>,
) -> (DepthImage, Vec<bool>) {
    let (h, w) = (gt.height, gt.width);
    let depth: Vec<f32> = match opts.protocol {
        Protocol::Make3d => {
            let d: Vec<f32> = pred_disp.data.iter().map(|v| 1.0 / v).collect();
            resize_nearest(&d, pred_disp.height, pred_disp.width, h, w)
        }
        _ => resize_linear(&pred_disp.data, pred_disp.height, pred_disp.width, h, w)
            .into_iter()
            .map(|v| 1.0 / v)
            .collect(),
    };
    let r = ratio.unwrap_or(1.0) as f32 * opts.pred_depth_scale_factor;
    let (lo, hi) = match opts.protocol {
        Protocol::Make3d => (0.0, MAKE3D_MAX_DEPTH),
        _ => (MIN_EVAL_DEPTH, MAX_EVAL_DEPTH),
    };
    let depth = depth.into_iter().map(|d| (d * r).clamp(lo, hi)).collect();
    let [r0, r1, c0, c1] = match opts.protocol {
        Protocol::Eigen => eigen_crop(h, w),
        _ => [0, h, 0, w],
    };
    let mask = (0..h * w)
        .map(|i| {
            let (row, col) = (i / w, i % w);
            let v = gt.data[i];
            let inside = row >= r0 && row < r1 && col >= c0 && col < c1;
            inside
                && match opts.protocol {
                    Protocol::Eigen => v > MIN_EVAL_DEPTH && v < MAX_EVAL_DEPTH,
                    Protocol::Benchmark => v > 0.0,
                    Protocol::Make3d => v > 0.0 && v < MAKE3D_MAX_DEPTH,
                }
        })
        .collect();
    (
        DepthImage {
            height: h,
            width: w,
            data: depth,
        },
        mask,
    )
}

/// Column names and values of Monodepth2's table for a protocol.
pub fn depth_columns(protocol: Protocol, m: &DepthMetrics) -> Vec<(&'static str, f64)> {
    match protocol {
        Protocol::Make3d => vec![
            ("abs_rel", m.abs_rel),
            ("sq_rel", m.sq_rel),
            ("rmse", m.rmse),
            ("log10", m.log10),
            ("rmse_log10", m.rmse_log10),
        ],
        _ => vec![
            ("abs_rel", m.abs_rel),
            ("sq_rel", m.sq_rel),
            ("rmse", m.rmse),
            ("rmse_log", m.rmse_log),
            ("a1", m.a1),
            ("a2", m.a2),
            ("a3", m.a3),
        ],
    }
}

fn opt4(v: Option<f64>) -> String {
    v.map_or_else(|| "n/a".into(), |v| format!("{v:.4}"))
}

/// The odometry table's columns for one sequence.
pub fn odometry_columns(r: &OdometryReport) -> Vec<(&'static str, String)> {
    vec![
        ("frames", r.num_frames.to_string()),
        ("e_t (%)", opt4(r.e_t_percent)),
        ("e_r (deg/100m)", opt4(r.e_r_deg_per_100m)),
        ("ATE (m)", format!("{:.4}", r.ate_m)),
        ("RPE (m)", format!("{:.4}", r.rpe_trans_m)),
        ("RPE (deg)", format!("{:.4}", r.rpe_rot_deg)),
        (
            "alignment",
            format!("{} (scale {:.4})", r.alignment, r.scale),
        ),
    ]
}

/// HTML text escaping.
fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// Markdown table-cell escaping.
fn md(s: &str) -> String {
    s.replace('|', "\\|").replace('\n', " ")
}

/// A file-name-safe form of a sequence name.
fn file_safe(s: &str) -> String {
    s.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

struct SampleFiles {
    name: String,
    input: String,
    pred: String,
    error: String,
    metrics: Option<DepthMetrics>,
}

struct TrajFile {
    svg: String,
    caption: String,
}

/// Writes `report.html` and `report.md` (and their pictures) into `dir`, creating it;
/// returns the path of `report.html`.
///
/// # Errors
/// A file that cannot be written (named), or a sample whose maps do not fit together.
pub fn write_report(dir: &Path, inputs: &ReportInputs) -> Result<PathBuf, RenderError> {
    std::fs::create_dir_all(dir).map_err(|e| RenderError::Write {
        path: dir.to_path_buf(),
        message: e.to_string(),
    })?;
    let write_text = |name: &str, text: &str| -> Result<(), RenderError> {
        let path = dir.join(name);
        std::fs::write(&path, text).map_err(|e| RenderError::Write {
            path,
            message: e.to_string(),
        })
    };

    // Depth pictures.
    let mut samples = Vec::new();
    if let Some(d) = &inputs.depth {
        for (k, s) in d.samples.iter().enumerate() {
            let result = d.report.per_image.iter().find(|r| r.index == s.index);
            let ratio = result.and_then(|r| r.ratio);
            let (depth, mask) = scored_depth(&s.pred_disp, &s.gt, &d.report.options, ratio);
            let err = error_map(&depth, &s.gt, &mask)?;
            let (ih, iw) = (s.image.height, s.image.width);
            let disp = if (s.pred_disp.height, s.pred_disp.width) == (ih, iw) {
                s.pred_disp.clone()
            } else {
                DepthImage {
                    height: ih,
                    width: iw,
                    data: resize_linear(
                        &s.pred_disp.data,
                        s.pred_disp.height,
                        s.pred_disp.width,
                        ih,
                        iw,
                    ),
                }
            };
            let files = SampleFiles {
                name: s.name.clone(),
                input: format!("report_depth_{k:02}_input.png"),
                pred: format!("report_depth_{k:02}_pred.png"),
                error: format!("report_depth_{k:02}_error.png"),
                metrics: result.map(|r| r.metrics),
            };
            write_png(dir.join(&files.input), &s.image)?;
            write_png(dir.join(&files.pred), &colorize_disparity(&disp))?;
            write_png(dir.join(&files.error), &err)?;
            samples.push(files);
        }
    }

    // Trajectory plots.
    let mut trajs: Vec<Option<TrajFile>> = Vec::new();
    for (k, seq) in inputs.odometry.iter().enumerate() {
        let Some((gt, pred)) = &seq.trajectories else {
            trajs.push(None);
            continue;
        };
        let (gt_r, pred_r) = (rebase_to_first(gt), rebase_to_first(pred));
        let (aligned, caption) = match fit_alignment(&gt_r, &pred_r, seq.report.alignment) {
            Ok(sim) => (
                apply_alignment(&pred_r, &sim),
                format!(
                    "sequence {}: prediction (red) over the ground truth (black), both from \
                     their first frame, the prediction aligned {} (scale {:.4})",
                    seq.sequence, seq.report.alignment, sim.scale
                ),
            ),
            Err(e) => (
                pred_r.clone(),
                format!(
                    "sequence {}: prediction (red) over the ground truth (black), unaligned \
                     ({e})",
                    seq.sequence
                ),
            ),
        };
        let svg = format!("report_traj_{k:02}_{}.svg", file_safe(&seq.sequence));
        write_text(&svg, &trajectory_svg(&gt_r, &aligned))?;
        trajs.push(Some(TrajFile { svg, caption }));
    }

    let html = html(inputs, &samples, &trajs);
    let mdown = markdown(inputs, &samples, &trajs);
    write_text("report.md", &mdown)?;
    write_text("report.html", &html)?;
    Ok(dir.join("report.html"))
}

fn error_legend_html() -> String {
    let mut s = String::from("<p class=\"legend\">abs-rel error: ");
    let mut lo = 0.0f32;
    for (hi, c) in ERROR_BINS {
        let label = if hi.is_finite() {
            format!("{:.3}–{:.3}", lo * ERROR_UNIT, hi * ERROR_UNIT)
        } else {
            format!("≥ {:.3}", lo * ERROR_UNIT)
        };
        let _ = write!(
            s,
            "<span style=\"background:rgb({},{},{});color:{}\">{label}</span> ",
            c[0],
            c[1],
            c[2],
            if c[0] as u32 + c[1] as u32 + c[2] as u32 > 400 {
                "#000"
            } else {
                "#fff"
            }
        );
        lo = hi;
    }
    s.push_str("; black: not scored.</p>\n");
    s
}

fn html(inputs: &ReportInputs, samples: &[SampleFiles], trajs: &[Option<TrajFile>]) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n<title>{}</title>",
        esc(&inputs.title)
    );
    s.push_str(
        "<style>\nbody{font-family:sans-serif;margin:2em;max-width:1400px}\n\
         table{border-collapse:collapse;margin:0.5em 0}\n\
         th,td{border:1px solid #bbb;padding:0.25em 0.6em;text-align:right}\n\
         th{background:#f0f0f0}\ntd.l,th.l{text-align:left}\n\
         .row{display:flex;gap:0.5em;flex-wrap:wrap;align-items:flex-start}\n\
         figure{margin:0}\nfigure img{max-width:100%}\nfigcaption{font-size:0.85em;color:#444}\n\
         .legend span{padding:0 0.3em;font-size:0.8em}\n</style>\n</head>\n<body>\n",
    );
    let _ = writeln!(s, "<h1>{}</h1>", esc(&inputs.title));
    if !inputs.header.is_empty() {
        s.push_str("<table>\n");
        for (k, v) in &inputs.header {
            let _ = writeln!(
                s,
                "<tr><th class=\"l\">{}</th><td class=\"l\">{}</td></tr>",
                esc(k),
                esc(v)
            );
        }
        s.push_str("</table>\n");
    }
    if !inputs.notes.is_empty() {
        s.push_str("<ul>\n");
        for n in &inputs.notes {
            let _ = writeln!(s, "<li>{}</li>", esc(n));
        }
        s.push_str("</ul>\n");
    }
    if let Some(d) = &inputs.depth {
        let o = &d.report.options;
        let _ = writeln!(
            s,
            "<h2>Depth</h2>\n<p>{} images, protocol {}{}{}</p>",
            d.report.images,
            o.protocol,
            if o.median_scaling {
                ", per-image median scaling"
            } else {
                ""
            },
            d.report.ratios.map_or(String::new(), |r| format!(
                " (scaling ratios: median {:.3}, std {:.3})",
                r.median, r.std
            ))
        );
        let cols = depth_columns(o.protocol, &d.report.mean);
        s.push_str("<table>\n<tr>");
        for (name, _) in &cols {
            let _ = write!(s, "<th>{name}</th>");
        }
        s.push_str("</tr>\n<tr>");
        for (_, v) in &cols {
            let _ = write!(s, "<td>{v:.3}</td>");
        }
        s.push_str("</tr>\n</table>\n");
        if !samples.is_empty() {
            s.push_str("<h3>Samples</h3>\n");
            s.push_str(&error_legend_html());
            for f in samples {
                let _ = writeln!(s, "<h4>{}</h4>", esc(&f.name));
                if let Some(m) = &f.metrics {
                    let cols = depth_columns(o.protocol, m);
                    let line: Vec<String> =
                        cols.iter().map(|(n, v)| format!("{n} {v:.3}")).collect();
                    let _ = writeln!(s, "<p>{}</p>", line.join(", "));
                }
                let _ = writeln!(
                    s,
                    "<div class=\"row\">\n<figure><img src=\"{}\" alt=\"input\"><figcaption>input</figcaption></figure>\n\
                     <figure><img src=\"{}\" alt=\"prediction\"><figcaption>predicted disparity (magma, 95th percentile)</figcaption></figure>\n\
                     <figure><img src=\"{}\" alt=\"error\"><figcaption>abs-rel error on scored pixels</figcaption></figure>\n</div>",
                    f.input, f.pred, f.error
                );
            }
        }
    }
    if !inputs.odometry.is_empty() {
        s.push_str("<h2>Odometry</h2>\n<table>\n<tr><th class=\"l\">sequence</th>");
        for (name, _) in odometry_columns(&inputs.odometry[0].report) {
            let _ = write!(s, "<th>{}</th>", esc(name));
        }
        s.push_str("</tr>\n");
        for seq in &inputs.odometry {
            let _ = write!(s, "<tr><td class=\"l\">{}</td>", esc(&seq.sequence));
            for (_, v) in odometry_columns(&seq.report) {
                let _ = write!(s, "<td>{}</td>", esc(&v));
            }
            s.push_str("</tr>\n");
        }
        s.push_str("</table>\n<div class=\"row\">\n");
        for t in trajs.iter().flatten() {
            let _ = writeln!(
                s,
                "<figure><img src=\"{}\" alt=\"trajectory\"><figcaption>{}</figcaption></figure>",
                t.svg,
                esc(&t.caption)
            );
        }
        s.push_str("</div>\n");
        let _ = writeln!(
            s,
            "<p>ground truth <span style=\"color:{GT_COLOUR}\">&#9632;</span>, prediction \
             <span style=\"color:{PRED_COLOUR}\">&#9632;</span></p>"
        );
    }
    s.push_str("</body>\n</html>\n");
    s
}

fn markdown(inputs: &ReportInputs, samples: &[SampleFiles], trajs: &[Option<TrajFile>]) -> String {
    let mut s = format!("# {}\n\n", inputs.title);
    for (k, v) in &inputs.header {
        let _ = writeln!(s, "- **{k}**: {v}");
    }
    if !inputs.header.is_empty() {
        s.push('\n');
    }
    for n in &inputs.notes {
        let _ = writeln!(s, "> note: {n}");
    }
    if !inputs.notes.is_empty() {
        s.push('\n');
    }
    if let Some(d) = &inputs.depth {
        let o = &d.report.options;
        let _ = writeln!(
            s,
            "## Depth\n\n{} images, protocol {}{}\n",
            d.report.images,
            o.protocol,
            if o.median_scaling {
                ", per-image median scaling"
            } else {
                ""
            }
        );
        let cols = depth_columns(o.protocol, &d.report.mean);
        let names: Vec<&str> = cols.iter().map(|(n, _)| *n).collect();
        let _ = writeln!(s, "| {} |", names.join(" | "));
        let _ = writeln!(s, "|{}", "---:|".repeat(cols.len()));
        let vals: Vec<String> = cols.iter().map(|(_, v)| format!("{v:.3}")).collect();
        let _ = writeln!(s, "| {} |\n", vals.join(" | "));
        if !samples.is_empty() {
            s.push_str(
                "Samples: input, predicted disparity (magma, 95th percentile), abs-rel error \
                 (blue < 5 %, yellow to red as the error doubles, black not scored).\n\n",
            );
            s.push_str("| sample | input | prediction | error |\n|---|---|---|---|\n");
            for f in samples {
                let _ = writeln!(
                    s,
                    "| {} | ![input]({}) | ![prediction]({}) | ![error]({}) |",
                    md(&f.name),
                    f.input,
                    f.pred,
                    f.error
                );
            }
            s.push('\n');
        }
    }
    if let Some(first) = inputs.odometry.first() {
        s.push_str("## Odometry\n\n");
        let names: Vec<&str> = odometry_columns(&first.report)
            .iter()
            .map(|(n, _)| *n)
            .collect();
        let _ = writeln!(s, "| sequence | {} |", names.join(" | "));
        let _ = writeln!(s, "|---|{}", "---:|".repeat(names.len()));
        for seq in &inputs.odometry {
            let vals: Vec<String> = odometry_columns(&seq.report)
                .into_iter()
                .map(|(_, v)| md(&v))
                .collect();
            let _ = writeln!(s, "| {} | {} |", md(&seq.sequence), vals.join(" | "));
        }
        s.push('\n');
        for t in trajs.iter().flatten() {
            let _ = writeln!(s, "![trajectory]({})\n\n{}\n", t.svg, t.caption);
        }
    }
    s
}
