//! The coordinator's status page: what a [`StatusSnapshot`] holds, rendered server-side as
//! one HTML document with inline SVG charts (nothing is loaded from elsewhere, no script).
//!
//! Every value a test or a tool may want carries a stable `id` or `data-*` attribute with the
//! exact number (Rust's shortest round-trip formatting, which parses back to the same `f64`
//! as the `/metrics` value): `#committed-step`, `#total-steps`, `#epoch`,
//! `#images-per-second`, `#loss-total`, `#loss-photometric`, `#loss-smoothness`,
//! `#allreduce-seconds`, `#data-wait-seconds`, `#workers-joined`, `#workers-expected`,
//! `#run-state[data-state]`; one `tr.worker[data-rank][data-health][data-up]
//! [data-last-step][data-images-per-second]` per rank; `svg#loss-curve[data-points]`,
//! `svg#throughput-curve[data-points]`; `section#eval[data-run][data-step]` with
//! `td.eval-metric[data-metric][data-value]`, `img.depth-map`, `img.trajectory`.

use std::collections::BTreeMap;
use std::fmt::Write as _;

/// One rank as the coordinator sees it.
#[derive(Debug, Clone, Default)]
pub struct WorkerRow {
    pub rank: usize,
    pub host: String,
    pub address: String,
    pub backend: String,
    /// waiting | joined | healthy | late | lost | finished
    pub health: String,
    pub up: bool,
    pub heartbeat_age_seconds: Option<f64>,
    pub last_step: u64,
    pub images_per_second: f64,
    pub data_wait_seconds: f64,
    pub allreduce_seconds: f64,
}

/// One committed step on the curves.
#[derive(Debug, Clone, Copy, Default)]
pub struct CurvePoint {
    pub step: u64,
    pub loss: f64,
    pub photometric: f64,
    pub smoothness: f64,
    pub images_per_second: f64,
}

/// A picture of the latest evaluation (served by the same server).
#[derive(Debug, Clone)]
pub struct EvalImage {
    pub url: String,
    pub caption: String,
}

/// The latest evaluation of the run, from the store's `eval_index.json` and `results.json`.
#[derive(Debug, Clone, Default)]
pub struct EvalView {
    pub run: String,
    pub step: u64,
    pub created: String,
    pub metrics: BTreeMap<String, f64>,
    /// Step → metrics of every evaluated checkpoint (the index).
    pub history: BTreeMap<u64, BTreeMap<String, f64>>,
    pub depth_maps: Vec<EvalImage>,
    pub trajectories: Vec<EvalImage>,
    pub report_url: Option<String>,
}

/// Everything the page shows.
#[derive(Debug, Clone, Default)]
pub struct StatusSnapshot {
    pub run: String,
    pub store: String,
    /// waiting | training | finished | failed
    pub state: String,
    pub failure: Option<String>,
    pub workers_expected: usize,
    pub workers_joined: usize,
    pub workers: Vec<WorkerRow>,
    pub committed_step: u64,
    pub total_steps: u64,
    pub resumed_from: u64,
    pub epoch: u32,
    pub elapsed_seconds: f64,
    /// The last committed step's values (NaN before the first).
    pub images_per_second: f64,
    pub loss: f64,
    pub photometric: f64,
    pub smoothness: f64,
    pub allreduce_seconds: f64,
    pub data_wait_seconds: f64,
    pub curve: Vec<CurvePoint>,
    pub eval: Option<EvalView>,
    /// Why the evaluation could not be read (shown instead of it).
    pub eval_error: Option<String>,
}

/// HTML-escapes text and attribute values.
pub fn escape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

/// A number for people: four significant digits, `—` for NaN.
fn human(v: f64) -> String {
    if v.is_nan() {
        "—".into()
    } else if v == 0.0 {
        "0".into()
    } else if (1e-3..1e5).contains(&v.abs()) {
        let digits = (3 - v.abs().log10().floor() as i32).clamp(0, 6) as usize;
        format!("{v:.digits$}")
    } else {
        format!("{v:.3e}")
    }
}

/// `<span id=.. data-value=..>human</span>`.
fn value_span(id: &str, v: f64) -> String {
    format!(
        "<span id=\"{id}\" class=\"value\" data-value=\"{v}\">{}</span>",
        human(v)
    )
}

/// One series of a chart.
pub struct Series<'a> {
    pub label: &'a str,
    pub colour: &'a str,
    pub points: Vec<(f64, f64)>,
}

/// An inline SVG line chart with axes, min/max ticks and a legend. `data-points` holds the
/// number of points of the first series.
pub fn line_chart(id: &str, title: &str, x_label: &str, series: &[Series<'_>]) -> String {
    let (w, h) = (560.0, 220.0);
    let (left, right, top, bottom) = (64.0, 12.0, 28.0, 36.0);
    let finite = |p: &&(f64, f64)| p.0.is_finite() && p.1.is_finite();
    let all: Vec<(f64, f64)> = series
        .iter()
        .flat_map(|s| s.points.iter().filter(finite).copied())
        .collect();
    let n = series.first().map(|s| s.points.len()).unwrap_or(0);
    let mut svg = String::new();
    let _ = write!(
        svg,
        "<svg id=\"{id}\" class=\"chart\" data-points=\"{n}\" xmlns=\"http://www.w3.org/2000/svg\" \
         width=\"{w}\" height=\"{h}\" viewBox=\"0 0 {w} {h}\" role=\"img\" aria-label=\"{t}\">\
         <rect x=\"0\" y=\"0\" width=\"{w}\" height=\"{h}\" fill=\"#ffffff\"/>\
         <text x=\"{left}\" y=\"16\" font-size=\"13\" font-weight=\"bold\" fill=\"#222\">{t}</text>",
        t = escape(title)
    );
    if all.is_empty() {
        let _ = write!(
            svg,
            "<text x=\"{}\" y=\"{}\" font-size=\"12\" fill=\"#888\" text-anchor=\"middle\">no data yet</text></svg>",
            w / 2.0,
            h / 2.0
        );
        return svg;
    }
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, y) in &all {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    if x1 - x0 < 1e-12 {
        x0 -= 0.5;
        x1 += 0.5;
    }
    if y1 - y0 < 1e-12 {
        let pad = (y0.abs() * 0.05).max(1e-6);
        y0 -= pad;
        y1 += pad;
    }
    let (pw, ph) = (w - left - right, h - top - bottom);
    let sx = |x: f64| left + (x - x0) / (x1 - x0) * pw;
    let sy = |y: f64| top + (1.0 - (y - y0) / (y1 - y0)) * ph;
    // Axes and the min/max ticks.
    let _ = write!(
        svg,
        "<line x1=\"{left}\" y1=\"{top}\" x2=\"{left}\" y2=\"{yb}\" stroke=\"#444\"/>\
         <line x1=\"{left}\" y1=\"{yb}\" x2=\"{xr}\" y2=\"{yb}\" stroke=\"#444\"/>\
         <text x=\"{lt}\" y=\"{yt}\" font-size=\"11\" text-anchor=\"end\" fill=\"#444\">{ymax}</text>\
         <text x=\"{lt}\" y=\"{yb}\" font-size=\"11\" text-anchor=\"end\" fill=\"#444\">{ymin}</text>\
         <text x=\"{left}\" y=\"{xt}\" font-size=\"11\" fill=\"#444\">{xmin}</text>\
         <text x=\"{xr}\" y=\"{xt}\" font-size=\"11\" text-anchor=\"end\" fill=\"#444\">{xmax}</text>\
         <text x=\"{xm}\" y=\"{xt}\" font-size=\"11\" text-anchor=\"middle\" fill=\"#444\">{xl}</text>",
        yb = top + ph,
        xr = left + pw,
        lt = left - 4.0,
        yt = top + 4.0,
        xt = top + ph + 16.0,
        xm = left + pw / 2.0,
        ymax = human(y1),
        ymin = human(y0),
        xmin = human(x0),
        xmax = human(x1),
        xl = escape(x_label),
    );
    for (k, s) in series.iter().enumerate() {
        let pts: Vec<String> = s
            .points
            .iter()
            .filter(finite)
            .map(|&(x, y)| format!("{:.1},{:.1}", sx(x), sy(y)))
            .collect();
        if pts.len() == 1 {
            let _ = write!(
                svg,
                "<circle cx=\"{}\" cy=\"{}\" r=\"3\" fill=\"{}\"/>",
                pts[0].split(',').next().unwrap_or("0"),
                pts[0].split(',').nth(1).unwrap_or("0"),
                s.colour
            );
        } else {
            let _ = write!(
                svg,
                "<polyline class=\"series\" data-label=\"{}\" fill=\"none\" stroke=\"{}\" stroke-width=\"2\" points=\"{}\"/>",
                escape(s.label),
                s.colour,
                pts.join(" ")
            );
        }
        let lx = left + pw - 150.0;
        let ly = top + 4.0 + 14.0 * k as f64;
        let _ = write!(
            svg,
            "<rect x=\"{lx}\" y=\"{ly}\" width=\"10\" height=\"10\" fill=\"{c}\"/>\
             <text x=\"{tx}\" y=\"{ty}\" font-size=\"11\" fill=\"#222\">{l}</text>",
            c = s.colour,
            tx = lx + 14.0,
            ty = ly + 9.0,
            l = escape(s.label)
        );
    }
    svg.push_str("</svg>");
    svg
}

const STYLE: &str = "body{font-family:sans-serif;margin:24px;color:#222;background:#f6f7f9}\
h1{font-size:22px;margin:0 0 4px}h2{font-size:17px;margin:24px 0 8px}\
.cards{display:flex;flex-wrap:wrap;gap:12px}.card{background:#fff;border:1px solid #d8dce2;\
border-radius:6px;padding:10px 14px;min-width:140px}.card .label{font-size:12px;color:#667}\
.card .value{font-size:20px;font-weight:bold}table{border-collapse:collapse;background:#fff}\
td,th{border:1px solid #d8dce2;padding:4px 10px;font-size:13px;text-align:left}\
tr[data-health=lost] td,tr[data-health=waiting] td{color:#b00020}\
.state-failed{color:#b00020}.state-finished{color:#1b7f3b}.state-training{color:#1f5fbf}\
.charts{display:flex;flex-wrap:wrap;gap:12px}.chart{border:1px solid #d8dce2;border-radius:6px}\
.images{display:flex;flex-wrap:wrap;gap:8px}.images figure{margin:0;background:#fff;\
border:1px solid #d8dce2;padding:4px}.images figcaption{font-size:11px;color:#667}\
.images img{display:block;max-width:420px}.muted{color:#889;font-size:12px}";

/// The whole page. `refresh_seconds` > 0 adds a meta refresh.
pub fn render(s: &StatusSnapshot, refresh_seconds: u32) -> String {
    let mut h = String::new();
    let _ = write!(
        h,
        "<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\">\
         <meta name=\"viewport\" content=\"width=device-width\">{}\
         <title>scipad · {}</title><style>{STYLE}</style></head><body>",
        if refresh_seconds > 0 {
            format!("<meta http-equiv=\"refresh\" content=\"{refresh_seconds}\">")
        } else {
            String::new()
        },
        escape(&s.run)
    );
    let _ = write!(
        h,
        "<h1>scipad run <span id=\"run-name\">{}</span></h1>\
         <div class=\"muted\">store <span id=\"store\">{}</span> · running for \
         <span id=\"elapsed-seconds\" data-value=\"{}\">{:.0}</span> s{}</div>",
        escape(&s.run),
        escape(&s.store),
        s.elapsed_seconds,
        s.elapsed_seconds,
        if s.resumed_from > 0 {
            format!(
                " · resumed from step <span id=\"resumed-from\" data-value=\"{0}\">{0}</span>",
                s.resumed_from
            )
        } else {
            String::new()
        }
    );
    let _ = write!(
        h,
        "<h2>Progress</h2><div class=\"cards\">\
         <div class=\"card\"><div class=\"label\">state</div><div class=\"value state-{st}\" \
         id=\"run-state\" data-state=\"{st}\">{st}</div></div>\
         <div class=\"card\"><div class=\"label\">step</div><div class=\"value\">\
         <span id=\"committed-step\" data-value=\"{c}\">{c}</span> / \
         <span id=\"total-steps\" data-value=\"{t}\">{t}</span></div>\
         <progress id=\"progress\" max=\"{t}\" value=\"{c}\"></progress></div>\
         <div class=\"card\"><div class=\"label\">epoch</div><div class=\"value\">\
         <span id=\"epoch\" data-value=\"{e}\">{e}</span></div></div>\
         <div class=\"card\"><div class=\"label\">images/s (all workers)</div><div class=\"value\">{ips}</div></div>\
         <div class=\"card\"><div class=\"label\">loss</div><div class=\"value\">{loss}</div></div>\
         <div class=\"card\"><div class=\"label\">photometric</div><div class=\"value\">{ph}</div></div>\
         <div class=\"card\"><div class=\"label\">smoothness</div><div class=\"value\">{sm}</div></div>\
         <div class=\"card\"><div class=\"label\">all-reduce s (slowest)</div><div class=\"value\">{ar}</div></div>\
         <div class=\"card\"><div class=\"label\">batch wait s (longest)</div><div class=\"value\">{dw}</div></div>\
         </div>",
        st = escape(&s.state),
        c = s.committed_step,
        t = s.total_steps,
        e = s.epoch,
        ips = value_span("images-per-second", s.images_per_second),
        loss = value_span("loss-total", s.loss),
        ph = value_span("loss-photometric", s.photometric),
        sm = value_span("loss-smoothness", s.smoothness),
        ar = value_span("allreduce-seconds", s.allreduce_seconds),
        dw = value_span("data-wait-seconds", s.data_wait_seconds),
    );
    if let Some(f) = &s.failure {
        let _ = write!(
            h,
            "<p id=\"failure\" class=\"state-failed\">{}</p>",
            escape(f)
        );
    }

    let _ = write!(
        h,
        "<h2>Workers (<span id=\"workers-joined\" data-value=\"{j}\">{j}</span> of \
         <span id=\"workers-expected\" data-value=\"{n}\">{n}</span>)</h2>\
         <table id=\"workers\"><tr><th>rank</th><th>health</th><th>host</th><th>address</th>\
         <th>backend</th><th>last heartbeat</th><th>last step</th><th>images/s</th>\
         <th>batch wait s</th><th>all-reduce s</th></tr>",
        j = s.workers_joined,
        n = s.workers_expected
    );
    for w in &s.workers {
        let _ = write!(
            h,
            "<tr class=\"worker\" data-rank=\"{r}\" data-health=\"{hl}\" data-up=\"{up}\" \
             data-last-step=\"{ls}\" data-images-per-second=\"{ips}\">\
             <td>{r}</td><td class=\"health\">{hl}</td><td>{host}</td><td>{addr}</td><td>{be}</td>\
             <td>{age}</td><td>{ls}</td><td>{ipsh}</td><td>{dw}</td><td>{ar}</td></tr>",
            r = w.rank,
            hl = escape(&w.health),
            up = u8::from(w.up),
            ls = w.last_step,
            ips = w.images_per_second,
            host = escape(&w.host),
            addr = escape(&w.address),
            be = escape(if w.backend.is_empty() {
                "(run's)"
            } else {
                &w.backend
            }),
            age = w
                .heartbeat_age_seconds
                .map(|a| format!("{a:.1} s ago"))
                .unwrap_or_else(|| "—".into()),
            ipsh = human(w.images_per_second),
            dw = human(w.data_wait_seconds),
            ar = human(w.allreduce_seconds),
        );
    }
    h.push_str("</table>");

    let pts = |f: fn(&CurvePoint) -> f64| -> Vec<(f64, f64)> {
        s.curve.iter().map(|p| (p.step as f64, f(p))).collect()
    };
    let _ = write!(
        h,
        "<h2>Curves</h2><div class=\"charts\">{}{}</div>",
        line_chart(
            "loss-curve",
            "loss (mean over workers)",
            "step",
            &[
                Series {
                    label: "total",
                    colour: "#1f5fbf",
                    points: pts(|p| p.loss)
                },
                Series {
                    label: "photometric",
                    colour: "#d9730d",
                    points: pts(|p| p.photometric)
                },
                Series {
                    label: "smoothness ×10",
                    colour: "#2e9e4f",
                    points: pts(|p| p.smoothness * 10.0)
                },
            ],
        ),
        line_chart(
            "throughput-curve",
            "images/s (all workers)",
            "step",
            &[Series {
                label: "images/s",
                colour: "#7b3fbf",
                points: pts(|p| p.images_per_second)
            }],
        )
    );

    h.push_str("<h2>Latest evaluation</h2>");
    match (&s.eval, &s.eval_error) {
        (_, Some(e)) => {
            let _ = write!(
                h,
                "<p id=\"eval-error\" class=\"state-failed\">{}</p>",
                escape(e)
            );
        }
        (None, None) => h.push_str(
            "<p id=\"eval-none\" class=\"muted\">no evaluation yet (run <code>scipad-eval watch \
             --store …</code>)</p>",
        ),
        (Some(e), None) => render_eval(&mut h, e),
    }
    h.push_str("</body></html>\n");
    h
}

fn render_eval(h: &mut String, e: &EvalView) {
    let _ = write!(
        h,
        "<section id=\"eval\" data-run=\"{r}\" data-step=\"{st}\"><p>run {r}, step \
         <span id=\"eval-step\" data-value=\"{st}\">{st}</span>, evaluated {c}{rep}</p>\
         <table id=\"eval-metrics\"><tr><th>metric</th><th>value</th></tr>",
        r = escape(&e.run),
        st = e.step,
        c = escape(&e.created),
        rep = e
            .report_url
            .as_ref()
            .map(|u| format!(
                " · <a id=\"eval-report\" href=\"{}\">full report</a>",
                escape(u)
            ))
            .unwrap_or_default(),
    );
    for (k, v) in &e.metrics {
        let _ = write!(
            h,
            "<tr><td>{k}</td><td class=\"eval-metric\" data-metric=\"{k}\" data-value=\"{v}\">{}</td></tr>",
            human(*v),
            k = escape(k),
        );
    }
    h.push_str("</table>");
    // Each headline metric over the evaluated steps.
    let mut charts = String::new();
    for (id, metric, colour) in [
        ("eval-abs-rel-curve", "eigen/abs_rel", "#b00020"),
        ("eval-ate-curve", "odom/ate_m", "#1f5fbf"),
    ] {
        let points: Vec<(f64, f64)> = e
            .history
            .iter()
            .filter_map(|(&s, m)| m.get(metric).map(|&v| (s as f64, v)))
            .collect();
        if !points.is_empty() {
            charts.push_str(&line_chart(
                id,
                &format!("{metric} by checkpoint"),
                "step",
                &[Series {
                    label: metric,
                    colour,
                    points,
                }],
            ));
        }
    }
    if !charts.is_empty() {
        let _ = write!(h, "<div class=\"charts\">{charts}</div>");
    }
    if !e.depth_maps.is_empty() {
        h.push_str("<h2>Depth maps</h2><div class=\"images\" id=\"depth-maps\">");
        for i in &e.depth_maps {
            let _ = write!(
                h,
                "<figure><img class=\"depth-map\" src=\"{}\" alt=\"{c}\"><figcaption>{c}</figcaption></figure>",
                escape(&i.url),
                c = escape(&i.caption)
            );
        }
        h.push_str("</div>");
    }
    if !e.trajectories.is_empty() {
        h.push_str("<h2>Trajectories</h2><div class=\"images\" id=\"trajectories\">");
        for i in &e.trajectories {
            let _ = write!(
                h,
                "<figure><img class=\"trajectory\" src=\"{}\" alt=\"{c}\"><figcaption>{c}</figcaption></figure>",
                escape(&i.url),
                c = escape(&i.caption)
            );
        }
        h.push_str("</div>");
    }
    h.push_str("</section>");
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn values_are_in_data_attributes_exactly_and_text_is_escaped() {
        let s = StatusSnapshot {
            run: "r<1>".into(),
            state: "training".into(),
            loss: 0.123_456_789_012_345_67,
            images_per_second: 41.5,
            committed_step: 7,
            total_steps: 10,
            workers: vec![WorkerRow {
                rank: 1,
                health: "healthy".into(),
                up: true,
                host: "a&b".into(),
                ..Default::default()
            }],
            curve: (1..=7)
                .map(|i| CurvePoint {
                    step: i,
                    loss: 1.0 / i as f64,
                    ..Default::default()
                })
                .collect(),
            ..Default::default()
        };
        let h = render(&s, 0);
        // The attribute parses back to the very same f64.
        let at = h
            .find("id=\"loss-total\" class=\"value\" data-value=\"")
            .unwrap();
        let rest = &h[at..];
        let v = rest.split('"').nth(5).unwrap();
        assert_eq!(v.parse::<f64>().unwrap(), s.loss, "{v}");
        assert!(rest.contains(">0.1235<"));
        assert!(h.contains("r&lt;1&gt;") && h.contains("a&amp;b") && !h.contains("r<1>"));
        assert!(h.contains("data-rank=\"1\" data-health=\"healthy\" data-up=\"1\""));
        assert!(h.contains("id=\"loss-curve\" class=\"chart\" data-points=\"7\""));
        assert!(h.contains("<polyline"));
        assert!(!h.contains("http-equiv"));
        assert!(render(&s, 5).contains("http-equiv=\"refresh\" content=\"5\""));
        assert!(h.contains("id=\"eval-none\""));
        // Nothing external: the only URL is the SVG namespace.
        assert!(!h.replace("http://www.w3.org/2000/svg", "").contains("http"));
    }

    #[test]
    fn charts_survive_no_data_one_point_and_nan() {
        assert!(line_chart("c", "t", "x", &[]).contains("no data yet"));
        let one = line_chart(
            "c",
            "t",
            "x",
            &[Series {
                label: "a",
                colour: "#000",
                points: vec![(1.0, 2.0)],
            }],
        );
        assert!(one.contains("<circle"), "{one}");
        let nan = line_chart(
            "c",
            "t",
            "x",
            &[Series {
                label: "a",
                colour: "#000",
                points: vec![(1.0, f64::NAN), (2.0, 1.0), (3.0, 2.0)],
            }],
        );
        assert!(!nan.contains("NaN") && nan.contains("<polyline"), "{nan}");
        assert_eq!(human(f64::NAN), "—");
        assert_eq!(human(0.0123456), "0.01235");
        assert_eq!(human(1234.5678), "1235");
    }
}
