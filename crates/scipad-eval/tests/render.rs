//! Pictures and reports: magma against matplotlib's numbers, Monodepth2's percentile
//! normalisation, the error palette, PNG round trips, the trajectory SVG.

use scipad_eval::depth::DepthImage;
use scipad_eval::odometry::Pose;
use scipad_eval::render::{
    colorize_disparity, error_colour, error_map, magma, percentile, trajectory_svg, write_png,
    MAGMA,
};

#[test]
fn magma_matches_matplotlib() {
    // (matplotlib.colormaps['magma']([0, 128, 255])[:, :3] * 255).astype(np.uint8),
    // matplotlib 3.11.2.
    assert_eq!(MAGMA[0], [0, 0, 3]);
    assert_eq!(MAGMA[128], [182, 54, 121]);
    assert_eq!(MAGMA[255], [251, 252, 191]);
    // Out-of-range values take the end colours, as ScalarMappable.to_rgba gives them.
    assert_eq!(magma(-1.0, 0.0, 1.0), MAGMA[0]);
    assert_eq!(magma(1.5, 0.0, 1.0), MAGMA[255]);
    assert_eq!(magma(1.0, 0.0, 1.0), MAGMA[255]);
    assert_eq!(magma(f32::NAN, 0.0, 1.0), [0, 0, 0]);
}

#[test]
fn percentile_normalisation_as_monodepth2_test_simple() {
    // d = np.arange(100, dtype=np.float32).reshape(10, 10) * 0.01 + 0.1; vmax =
    // np.percentile(d, 95) = 1.0405; Normalize(d.min(), vmax) + magma, to uint8:
    // pixel 0 → [0,0,3], 1 → [0,0,6], 50 → [195,59,116], 94, 95, 99 → [251,252,191].
    let data: Vec<f32> = (0..100).map(|i| i as f32 * 0.01 + 0.1).collect();
    let vmax = percentile(&data, 95.0).unwrap();
    assert!((vmax - 1.0405).abs() < 1e-6, "{vmax}");
    let im = colorize_disparity(&DepthImage::new(10, 10, data));
    assert_eq!((im.width, im.height, im.data.len()), (10, 10, 300));
    for (i, want) in [
        (0, [0, 0, 3]),
        (1, [0, 0, 6]),
        (50, [195, 59, 116]),
        (94, [251, 252, 191]),
        (95, [251, 252, 191]),
        (99, [251, 252, 191]),
    ] {
        assert_eq!(im.pixel(i % 10, i / 10), want, "pixel {i}");
    }
    // The percentile ignores non-finite values; a constant map is all the first colour.
    assert_eq!(percentile(&[1.0, f32::NAN, 3.0], 50.0), Some(2.0));
    let flat = colorize_disparity(&DepthImage::new(2, 2, vec![0.3; 4]));
    assert!(flat.data.chunks(3).all(|c| c == MAGMA[0]));
}

#[test]
fn error_map_colours_abs_rel_and_blacks_out_unscored_pixels() {
    let gt = DepthImage::new(1, 4, vec![10.0, 10.0, 10.0, 0.0]);
    let pred = DepthImage::new(1, 4, vec![10.1, 11.5, 30.0, 5.0]);
    let im = error_map(&pred, &gt, &[true, true, true, false]).unwrap();
    assert_eq!(im.pixel(0, 0), error_colour(0.01)); // 1 %: blue
    assert_eq!(im.pixel(0, 0), [116, 173, 209]);
    assert_eq!(im.pixel(1, 0), [253, 174, 97]); // 15 %
    assert_eq!(im.pixel(2, 0), [165, 0, 38]); // 200 %
    assert_eq!(im.pixel(3, 0), [0, 0, 0]);
    assert!(error_map(&pred, &gt, &[true]).is_err());

    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("e.png");
    write_png(&path, &im).unwrap();
    let back = image::open(&path).unwrap().to_rgb8();
    assert_eq!((back.width(), back.height()), (4, 1));
    assert_eq!(back.as_raw(), &im.data);
}

/// Tags opened and closed in order (self-closing tags skipped), quotes balanced.
fn balanced(svg: &str) -> bool {
    let mut stack: Vec<String> = Vec::new();
    let mut rest = svg;
    while let Some(start) = rest.find('<') {
        let Some(end) = rest[start..].find('>') else {
            return false;
        };
        let tag = &rest[start + 1..start + end];
        rest = &rest[start + end + 1..];
        if !tag.matches('"').count().is_multiple_of(2) {
            return false;
        }
        if tag.starts_with('?') || tag.starts_with('!') || tag.ends_with('/') {
            continue;
        }
        let name: String = tag
            .trim_start_matches('/')
            .chars()
            .take_while(|c| !c.is_whitespace())
            .collect();
        if tag.starts_with('/') {
            if stack.pop().as_deref() != Some(name.as_str()) {
                return false;
            }
        } else {
            stack.push(name);
        }
    }
    stack.is_empty()
}

fn points_of(svg: &str, class: &str) -> usize {
    let key = format!("class=\"{class}\"");
    let line = svg.lines().find(|l| l.contains(&key)).expect("polyline");
    let p = line.split("points=\"").nth(1).unwrap();
    let p = &p[..p.find('"').unwrap()];
    p.split_whitespace()
        .inspect(|xy| {
            let (x, y) = xy.split_once(',').unwrap();
            assert!(x.parse::<f64>().unwrap().is_finite() && y.parse::<f64>().unwrap().is_finite());
        })
        .count()
}

#[test]
fn trajectory_svg_holds_both_paths_and_is_well_formed() {
    let gt: Vec<Pose> = (0..12)
        .map(|k| Pose::from_translation([0.3 * k as f64, 0.0, 2.0 * k as f64]))
        .collect();
    let pred: Vec<Pose> = (0..9)
        .map(|k| Pose::from_translation([0.0, 0.0, 1.8 * k as f64]))
        .collect();
    let svg = trajectory_svg(&gt, &pred);
    assert_eq!(points_of(&svg, "gt"), 12);
    assert_eq!(points_of(&svg, "pred"), 9);
    assert!(svg.contains("ground truth") && svg.contains("prediction"));
    assert!(svg.contains("x (m)") && svg.contains("z (m)"));
    assert!(balanced(&svg), "{svg}");
    // A single point (no extent) still gives a finite picture.
    let one = trajectory_svg(&gt[..1], &pred[..1]);
    assert!(!one.contains("NaN") && !one.contains("inf") && balanced(&one));

    // Python's XML parser, when there is one.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("t.svg");
    std::fs::write(&path, &svg).unwrap();
    let py = std::process::Command::new("python3")
        .args([
            "-c",
            "import sys, xml.etree.ElementTree as E; r = E.parse(sys.argv[1]).getroot(); \
             ns = '{http://www.w3.org/2000/svg}'; \
             print(len(r.findall(ns + 'polyline')))",
        ])
        .arg(&path)
        .output();
    match py {
        Ok(o) if o.status.success() => {
            assert_eq!(String::from_utf8_lossy(&o.stdout).trim(), "2");
        }
        Ok(o) if std::env::var_os("SCIPAD_REQUIRE_PY").is_some() => {
            panic!("python3 failed: {}", String::from_utf8_lossy(&o.stderr))
        }
        Err(e) if std::env::var_os("SCIPAD_REQUIRE_PY").is_some() => {
            panic!("python3 required (SCIPAD_REQUIRE_PY): {e}")
        }
        _ => eprintln!("python3 not available: XML checked by the tag balance only"),
    }
}
