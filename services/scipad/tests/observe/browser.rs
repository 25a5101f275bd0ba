//! The status page in a real headless browser (Debian's chromium): running it, the start
//! tags of the DOM it rendered (`--dump-dom`), and the checks shared by status_page.rs and
//! quickstart_observe.rs.

use std::collections::{BTreeMap, HashSet};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use scipad_telemetry::exposition::Exposition;

use super::{get, value};

/// `SCIPAD_CHROMIUM`, or `chromium` / `chromium-browser` on the PATH.
pub fn find_chromium() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("SCIPAD_CHROMIUM") {
        return Some(PathBuf::from(p));
    }
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path)
        .flat_map(|d| ["chromium", "chromium-browser"].map(|n| d.join(n)))
        .find(|p| p.is_file())
}

/// The browser, or `None` after a message saying that `test` is skipped; without one,
/// `SCIPAD_REQUIRE_CHROMIUM=1` (CI) fails instead.
pub fn chromium_or_skip(test: &str) -> Option<PathBuf> {
    let found = find_chromium();
    if found.is_none() {
        let msg = "chromium not found (apt-get install chromium, or set SCIPAD_CHROMIUM)";
        if std::env::var("SCIPAD_REQUIRE_CHROMIUM").as_deref() == Ok("1") {
            panic!("SCIPAD_REQUIRE_CHROMIUM=1: {msg}");
        }
        eprintln!("skipping {test}: {msg}");
    }
    found
}

/// Runs chromium headless with `args` + `url`, killed after a minute; returns stdout.
pub fn chromium(bin: &Path, profile: &Path, args: &[&str], url: &str) -> String {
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

/// The DOM of `url` as chromium rendered it.
pub fn rendered_dom(bin: &Path, profile: &Path, url: &str) -> (String, Dom) {
    let html = chromium(
        bin,
        profile,
        &["--dump-dom", "--virtual-time-budget=3000"],
        url,
    );
    let dom = Dom(tags(&html));
    (html, dom)
}

/// A start tag of the rendered DOM: its name and attributes (entities decoded).
#[derive(Debug, Clone)]
pub struct Tag {
    pub name: String,
    pub attrs: BTreeMap<String, String>,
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
pub fn tags(html: &str) -> Vec<Tag> {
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

pub struct Dom(pub Vec<Tag>);

impl Dom {
    pub fn by_id(&self, id: &str) -> &Tag {
        self.0
            .iter()
            .find(|t| t.attrs.get("id").map(String::as_str) == Some(id))
            .unwrap_or_else(|| panic!("no element #{id} in the rendered page"))
    }

    pub fn with_class<'a>(&'a self, class: &'a str) -> impl Iterator<Item = &'a Tag> + 'a {
        self.0.iter().filter(move |t| {
            t.attrs
                .get("class")
                .is_some_and(|c| c.split_whitespace().any(|x| x == class))
        })
    }

    /// `data-value` of `#id` as a number.
    pub fn number(&self, id: &str) -> f64 {
        attr_number(self.by_id(id), "data-value")
    }
}

pub fn attr_number(t: &Tag, attr: &str) -> f64 {
    let v = t
        .attrs
        .get(attr)
        .unwrap_or_else(|| panic!("{t:?} has no {attr}"));
    v.parse()
        .unwrap_or_else(|_| panic!("{attr}=\"{v}\" of {t:?} is not a number"))
}

/// The page of a finished run against the coordinator's `/metrics` (`m`, scraped from
/// `text`): the run's figures, and one finished row per worker (`workers` of them).
pub fn check_finished_run(dom: &Dom, html: &str, m: &Exposition, text: &str, workers: usize) {
    assert_eq!(dom.by_id("run-state").attrs["data-state"], "finished");
    assert_eq!(dom.by_id("run-name").name, "span");
    let pairs: [(&str, &str, &[(&str, &str)]); 11] = [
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
        ("workers-expected", "scipad_coord_workers_expected", &[]),
    ];
    for (id, metric, labels) in pairs {
        assert_eq!(
            dom.number(id),
            value(m, metric, labels, text),
            "#{id} vs {metric}"
        );
    }
    assert_eq!(dom.number("workers-joined"), workers as f64);
    let rows: Vec<&Tag> = dom
        .with_class("worker")
        .filter(|t| t.name == "tr")
        .collect();
    assert_eq!(rows.len(), workers, "{html}");
    for w in &rows {
        let rank = w.attrs["data-rank"].as_str();
        assert_eq!(w.attrs["data-health"], "finished", "{w:?}");
        let l: &[(&str, &str)] = &[("rank", rank)];
        assert_eq!(
            attr_number(w, "data-up"),
            value(m, "scipad_coord_worker_up", l, text)
        );
        assert_eq!(
            attr_number(w, "data-images-per-second"),
            value(m, "scipad_coord_worker_images_per_second", l, text)
        );
        assert_eq!(
            attr_number(w, "data-last-step"),
            value(m, "scipad_coord_worker_last_step", l, text)
        );
    }
}

/// The page's latest evaluation (`#eval`): run `run`, step `step`, and exactly the metrics
/// of that step's results.json.
pub fn check_latest_evaluation(dom: &Dom, run: &str, step: u64, results: &serde_json::Value) {
    let eval_section = dom.by_id("eval");
    assert_eq!(eval_section.attrs["data-run"], run);
    assert_eq!(attr_number(eval_section, "data-step"), step as f64);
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
}

/// The page's depth maps and trajectory plot: present, and served by the same server.
pub fn check_eval_images(dom: &Dom, html: &str, http_addr: SocketAddr) {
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
}

/// A 1280x2000 screenshot of `url` into `shot`: decoded, and far from one flat colour.
pub fn check_screenshot(bin: &Path, profile: &Path, url: &str, shot: &Path) {
    let shot_arg = format!("--screenshot={}", shot.display());
    chromium(
        bin,
        profile,
        &[
            shot_arg.as_str(),
            "--window-size=1280,2000",
            "--virtual-time-budget=3000",
        ],
        url,
    );
    let img = image::open(shot)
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
}
