//! The coordinator's status page in a real headless browser (Debian's chromium): a real run
//! (coordinator, two workers, the evaluation service, as separate processes on loopback),
//! the DOM as chromium rendered it (`--dump-dom`) against the coordinator's `/metrics` and
//! the evaluation JSON in the store, and a screenshot that must not be blank.
//!
//! Without chromium the test is skipped with a message, unless `SCIPAD_REQUIRE_CHROMIUM=1`
//! (CI), which makes it fail.

mod observe;

use std::collections::{BTreeMap, HashSet};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use observe::*;
use serde_json::Value;

const LIMIT: Duration = Duration::from_secs(600);
const STEPS: u64 = 4;

fn s(v: &[&str]) -> Vec<String> {
    v.iter().map(|x| x.to_string()).collect()
}

/// `SCIPAD_CHROMIUM`, or `chromium` / `chromium-browser` on the PATH.
fn find_chromium() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("SCIPAD_CHROMIUM") {
        return Some(PathBuf::from(p));
    }
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path)
        .flat_map(|d| ["chromium", "chromium-browser"].map(|n| d.join(n)))
        .find(|p| p.is_file())
}

/// Runs chromium headless with `args` + `url`, killed after a minute; returns stdout.
fn chromium(bin: &Path, profile: &Path, args: &[&str], url: &str) -> String {
    let mut child = Command::new(bin)
        .args([
            "--headless",
            // Root in a container has no user namespace for the sandbox.
            "--no-sandbox",
            "--disable-gpu",
            "--disable-dev-shm-usage",
            "--no-first-run",
            "--hide-scrollbars",
        ])
        .arg(format!("--user-data-dir={}", profile.display()))
        .args(args)
        .arg(url)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("{} starts: {e}", bin.display()));
    let started = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if started.elapsed() > Duration::from_secs(60) {
            let _ = child.kill();
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "chromium {args:?} failed ({}):\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

/// A start tag of the rendered DOM: its name and attributes (entities decoded).
#[derive(Debug, Clone)]
struct Tag {
    name: String,
    attrs: BTreeMap<String, String>,
}

fn decode_entities(s: &str) -> String {
    s.replace("&quot;", "\"")
        .replace("&#39;", "'")
        .replace("&lt;", "<")
        .replace("&gt;", ">")
        .replace("&nbsp;", "\u{a0}")
        .replace("&amp;", "&")
}

/// Every start tag of a serialised DOM (chromium writes attributes double-quoted).
fn tags(html: &str) -> Vec<Tag> {
    let mut out = Vec::new();
    let mut rest = html;
    while let Some(i) = rest.find('<') {
        rest = &rest[i + 1..];
        let name: String = rest
            .chars()
            .take_while(|c| c.is_ascii_alphanumeric() || *c == '-')
            .collect();
        if name.is_empty() {
            continue;
        }
        let mut body = &rest[name.len()..];
        let mut attrs = BTreeMap::new();
        loop {
            body = body.trim_start();
            if body.starts_with('>') || body.starts_with("/>") || body.is_empty() {
                break;
            }
            let key: String = body
                .chars()
                .take_while(|c| !c.is_whitespace() && *c != '=' && *c != '>')
                .collect();
            body = &body[key.len()..];
            if let Some(b) = body.strip_prefix("=\"") {
                let end = b.find('"').expect("a closing quote");
                attrs.insert(key.to_ascii_lowercase(), decode_entities(&b[..end]));
                body = &b[end + 1..];
            } else {
                attrs.insert(key.to_ascii_lowercase(), String::new());
                if key.is_empty() {
                    body = &body[1.min(body.len())..];
                }
            }
        }
        out.push(Tag {
            name: name.to_ascii_lowercase(),
            attrs,
        });
    }
    out
}

struct Dom(Vec<Tag>);

impl Dom {
    fn by_id(&self, id: &str) -> &Tag {
        self.0
            .iter()
            .find(|t| t.attrs.get("id").map(String::as_str) == Some(id))
            .unwrap_or_else(|| panic!("no element #{id} in the rendered page"))
    }

    fn with_class<'a>(&'a self, class: &'a str) -> impl Iterator<Item = &'a Tag> + 'a {
        self.0.iter().filter(move |t| {
            t.attrs
                .get("class")
                .is_some_and(|c| c.split_whitespace().any(|x| x == class))
        })
    }

    /// `data-value` of `#id` as a number.
    fn number(&self, id: &str) -> f64 {
        attr_number(self.by_id(id), "data-value")
    }
}

fn attr_number(t: &Tag, attr: &str) -> f64 {
    let v = t
        .attrs
        .get(attr)
        .unwrap_or_else(|| panic!("{t:?} has no {attr}"));
    v.parse()
        .unwrap_or_else(|_| panic!("{attr}=\"{v}\" of {t:?} is not a number"))
}

#[test]
fn the_status_page_shows_what_metrics_and_the_evaluation_say_in_a_real_browser() {
    let Some(browser) = find_chromium() else {
        let msg = "chromium not found (apt-get install chromium, or set SCIPAD_CHROMIUM)";
        if std::env::var("SCIPAD_REQUIRE_CHROMIUM").as_deref() == Ok("1") {
            panic!("SCIPAD_REQUIRE_CHROMIUM=1: {msg}");
        }
        eprintln!("skipping the status page test: {msg}");
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // As eval_watch.rs: two drives of six frames, whose split the evaluation scores.
    synth(d, 2, 6);
    let (port, http) = (free_port(), free_port());
    let coord_addr = format!("127.0.0.1:{port}");
    let http_addr: SocketAddr = format!("127.0.0.1:{http}").parse().unwrap();

    let mut args = s(&TINY);
    args.extend(s(&[
        "--listen",
        &coord_addr,
        "--workers",
        "2",
        "--data",
        "synth",
        "--store",
        "store",
        "--max-steps",
        &STEPS.to_string(),
        "--set",
        "optim.batch_size=1",
        "--set",
        "optim.epochs=5",
        "--set",
        "run.name=sp",
        "--set",
        "run.checkpoint_every=2",
        "--metrics",
        &http_addr.to_string(),
        "--linger",
        "300",
    ]));
    let coord = Proc::start("coordinator", env!("CARGO_BIN_EXE_scipad-coord"), &args, d);
    let worker = |name: &str| {
        Proc::start(
            name,
            env!("CARGO_BIN_EXE_scipad-worker"),
            &s(&[
                "--coord",
                &coord_addr,
                "--no-progress",
                "--data",
                "synth",
                "--store",
                "store",
            ]),
            d,
        )
    };
    let (mut w0, mut w1) = (worker("worker0"), worker("worker1"));
    let eval = Proc::start(
        "eval",
        env!("CARGO_BIN_EXE_scipad-eval"),
        &s(&[
            "watch",
            "--store",
            "store",
            "--run",
            "sp",
            "--data",
            "synth",
            "--split",
            "synth",
            "--kind",
            "both",
            "--batch-size",
            "4",
            "--poll-interval",
            "0.5",
            "--report",
            "--report-samples",
            "2",
        ]),
        d,
    );

    // While the run is on, the page is served and says so.
    let early = wait_for(
        LIMIT,
        || coord.output(),
        || get(http_addr, "/?refresh=0").ok(),
    );
    assert_eq!(early.status, 200);
    assert!(early.text().contains("id=\"run-state\""));

    w0.finish(LIMIT);
    w1.finish(LIMIT);
    // The last checkpoint evaluated, with its report files.
    let index: Value = wait_for(
        LIMIT,
        || format!("{}\n{}", eval.output(), coord.output()),
        || {
            let v: Value = serde_json::from_slice(
                &std::fs::read(d.join("store/runs/sp/eval_index.json")).ok()?,
            )
            .ok()?;
            v["results"].get(STEPS.to_string()).is_some().then_some(v)
        },
    );
    let results: Value = serde_json::from_slice(
        &std::fs::read(d.join(format!(
            "store/runs/sp/checkpoints/{STEPS:010}/eval/results.json"
        )))
        .unwrap(),
    )
    .unwrap();
    assert_eq!(
        index["results"][STEPS.to_string()]["metrics"],
        results["metrics"]
    );
    drop(eval);

    // The run has ended: /metrics and the page are stable now.
    let (text, m) = scrape(http_addr).unwrap();
    let url = format!("http://{http_addr}/?refresh=0");
    let profile = d.join("chromium-profile");
    let html = chromium(
        &browser,
        &profile,
        &["--dump-dom", "--virtual-time-budget=3000"],
        &url,
    );
    let dom = Dom(tags(&html));

    assert_eq!(dom.by_id("run-state").attrs["data-state"], "finished");
    assert_eq!(dom.by_id("run-name").name, "span");
    let pairs: [(&str, &str, &[(&str, &str)]); 10] = [
        ("committed-step", "scipad_coord_committed_step", &[]),
        ("total-steps", "scipad_coord_total_steps", &[]),
        ("epoch", "scipad_coord_epoch", &[]),
        ("images-per-second", "scipad_coord_images_per_second", &[]),
        ("loss-total", "scipad_coord_loss", &[("term", "total")]),
        (
            "loss-photometric",
            "scipad_coord_loss",
            &[("term", "photometric")],
        ),
        (
            "loss-smoothness",
            "scipad_coord_loss",
            &[("term", "smoothness")],
        ),
        (
            "allreduce-seconds",
            "scipad_coord_allreduce_last_seconds",
            &[],
        ),
        (
            "data-wait-seconds",
            "scipad_coord_data_wait_last_seconds",
            &[],
        ),
        ("workers-joined", "scipad_coord_workers_joined", &[]),
    ];
    for (id, metric, labels) in pairs {
        assert_eq!(
            dom.number(id),
            value(&m, metric, labels, &text),
            "#{id} vs {metric}"
        );
    }
    assert_eq!(dom.number("committed-step"), STEPS as f64);
    assert_eq!(
        dom.number("workers-expected"),
        value(&m, "scipad_coord_workers_expected", &[], &text)
    );
    let workers: Vec<&Tag> = dom
        .with_class("worker")
        .filter(|t| t.name == "tr")
        .collect();
    assert_eq!(workers.len(), 2, "{html}");
    for w in &workers {
        let rank = w.attrs["data-rank"].as_str();
        assert_eq!(w.attrs["data-health"], "finished", "{w:?}");
        let l: &[(&str, &str)] = &[("rank", rank)];
        assert_eq!(
            attr_number(w, "data-up"),
            value(&m, "scipad_coord_worker_up", l, &text)
        );
        assert_eq!(
            attr_number(w, "data-images-per-second"),
            value(&m, "scipad_coord_worker_images_per_second", l, &text)
        );
        assert_eq!(
            attr_number(w, "data-last-step"),
            value(&m, "scipad_coord_worker_last_step", l, &text)
        );
    }
    assert_eq!(
        attr_number(dom.by_id("loss-curve"), "data-points"),
        STEPS as f64
    );
    assert_eq!(
        attr_number(dom.by_id("throughput-curve"), "data-points"),
        STEPS as f64
    );
    assert!(
        dom.0.iter().any(|t| t.name == "polyline"),
        "the loss curve is drawn"
    );

    // The latest evaluation equals results.json of the newest step in eval_index.json.
    let eval_section = dom.by_id("eval");
    assert_eq!(eval_section.attrs["data-run"], "sp");
    assert_eq!(attr_number(eval_section, "data-step"), STEPS as f64);
    let shown: BTreeMap<String, f64> = dom
        .with_class("eval-metric")
        .map(|t| (t.attrs["data-metric"].clone(), attr_number(t, "data-value")))
        .collect();
    let expected: BTreeMap<String, f64> = results["metrics"]
        .as_object()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.as_f64().unwrap()))
        .collect();
    assert!(expected.contains_key("eigen/abs_rel") && expected.contains_key("odom/ate_m"));
    assert_eq!(shown, expected);
    // Depth maps and the trajectory plot come from the same server.
    let depth: Vec<&Tag> = dom.with_class("depth-map").collect();
    let traj: Vec<&Tag> = dom.with_class("trajectory").collect();
    assert!(!depth.is_empty() && !traj.is_empty(), "{html}");
    for (t, magic) in [(depth[0], &b"\x89PNG"[..]), (traj[0], &b"<svg"[..])] {
        let src = &t.attrs["src"];
        assert!(src.starts_with("/eval/"), "{src}");
        let r = get(http_addr, src).unwrap();
        assert_eq!(r.status, 200, "{src}");
        let head = &r.body[..r.body.len().min(512)];
        assert!(head.windows(magic.len()).any(|w| w == magic), "{src}");
    }
    assert_eq!(
        get(http_addr, "/eval/4/..%2Fmanifest.json").unwrap().status,
        400
    );
    // Nothing on the page points elsewhere.
    for t in &dom.0 {
        for attr in ["src", "href"] {
            if let Some(v) = t.attrs.get(attr) {
                assert!(
                    v.starts_with('/'),
                    "{} {attr}={v} is not served here",
                    t.name
                );
            }
        }
    }

    // The screenshot: decoded, and far from one flat colour.
    let shot = d.join("status.png");
    let shot_arg = format!("--screenshot={}", shot.display());
    chromium(
        &browser,
        &profile,
        &[
            shot_arg.as_str(),
            "--window-size=1280,2000",
            "--virtual-time-budget=3000",
        ],
        &url,
    );
    let img = image::open(&shot)
        .unwrap_or_else(|e| panic!("{}: {e}", shot.display()))
        .to_rgb8();
    assert_eq!(img.dimensions(), (1280, 2000));
    let colours: HashSet<[u8; 3]> = img.pixels().map(|p| p.0).collect();
    // Text, charts in four colours and magma depth maps: hundreds of colours; a blank or
    // failed page has one or a few.
    assert!(
        colours.len() > 64,
        "only {} distinct colours in the screenshot",
        colours.len()
    );
    let background = img.get_pixel(0, 0).0;
    let other = img.pixels().filter(|p| p.0 != background).count();
    assert!(
        other as f64 > 0.05 * (img.width() * img.height()) as f64,
        "the screenshot is almost all {background:?}"
    );
    drop(coord);
}
