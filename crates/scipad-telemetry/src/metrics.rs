//! The process-wide Prometheus registry and the metric sets of each service.
//!
//! One registry per process ([`registry`]); each service's set ([`coordinator`], [`worker`],
//! [`eval`]) registers its families the first time it is used, so a process exposes only
//! the families of the roles it plays. Recording is a few atomic operations and always on;
//! `--metrics ADDR` only decides whether anything serves them.
//!
//! Names follow Prometheus conventions: a `scipad_<service>_` prefix, base units (seconds,
//! bytes), counters ending in `_total`.

use std::sync::atomic::AtomicU64;
use std::sync::{LazyLock, Mutex};

use prometheus_client::encoding::prometheus_text;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{exponential_buckets, Histogram};
use prometheus_client::registry::Registry;

/// A gauge holding an `f64`.
pub type FloatGauge = Gauge<f64, AtomicU64>;
/// Labels of a family: (name, value) pairs.
pub type Labels = Vec<(&'static str, String)>;

static REGISTRY: LazyLock<Mutex<Registry>> = LazyLock::new(|| Mutex::new(Registry::default()));

/// Registers more metrics in the process registry (e.g. a service's own families).
pub fn with_registry<T>(f: impl FnOnce(&mut Registry) -> T) -> T {
    f(&mut REGISTRY.lock().unwrap_or_else(|e| e.into_inner()))
}

/// Content type of [`encode`]'s output (the Prometheus text format 0.0.4).
pub const CONTENT_TYPE: &str = prometheus_text::CONTENT_TYPE;

/// Every registered metric in the Prometheus text format.
pub fn encode() -> String {
    let mut out = String::new();
    with_registry(|r| prometheus_text::encode(&mut out, r)).expect("writing to a String");
    out
}

/// Durations from 1 ms to ~65 s (17 doubling buckets).
fn seconds_histogram() -> Histogram {
    Histogram::new(exponential_buckets(0.001, 2.0, 17))
}

fn labels<const N: usize>(pairs: [(&'static str, &str); N]) -> Labels {
    pairs.iter().map(|&(k, v)| (k, v.to_string())).collect()
}

fn counter(r: &mut Registry, name: &str, help: &str) -> Counter {
    let c = Counter::default();
    r.register(name, help, c.clone());
    c
}

fn gauge(r: &mut Registry, name: &str, help: &str) -> FloatGauge {
    let g = FloatGauge::default();
    r.register(name, help, g.clone());
    g
}

fn histogram(r: &mut Registry, name: &str, help: &str) -> Histogram {
    let h = seconds_histogram();
    r.register(name, help, h.clone());
    h
}

fn gauge_family(r: &mut Registry, name: &str, help: &str) -> Family<Labels, FloatGauge> {
    let f = Family::<Labels, FloatGauge>::default();
    r.register(name, help, f.clone());
    f
}

fn counter_family(r: &mut Registry, name: &str, help: &str) -> Family<Labels, Counter> {
    let f = Family::<Labels, Counter>::default();
    r.register(name, help, f.clone());
    f
}

/// `scipad_coord_*`: the coordinator's view of the run.
pub struct CoordinatorMetrics {
    pub workers_expected: FloatGauge,
    pub workers_joined: FloatGauge,
    /// Per rank: 1 while its heartbeats arrive in time, else 0 (a run that finished keeps
    /// its last value).
    pub worker_up: Family<Labels, FloatGauge>,
    pub worker_heartbeat_age: Family<Labels, FloatGauge>,
    pub worker_images_per_second: Family<Labels, FloatGauge>,
    pub worker_last_step: Family<Labels, FloatGauge>,
    pub steps_committed: Counter,
    pub committed_step: FloatGauge,
    pub total_steps: FloatGauge,
    pub epoch: FloatGauge,
    pub images_per_second: FloatGauge,
    pub images: Counter,
    /// term = total | photometric | smoothness: means over the ranks of the last step.
    pub loss: Family<Labels, FloatGauge>,
    pub step_seconds: Histogram,
    pub allreduce_seconds: Histogram,
    pub allreduce_last: FloatGauge,
    pub data_wait_seconds: Histogram,
    pub data_wait_last: FloatGauge,
    /// method (gRPC method name) and code (tonic's status code name, `Ok` included).
    pub rpc_requests: Family<Labels, Counter>,
    pub rpc_seconds: Family<Labels, Histogram>,
    /// kind = rpc | run_failed | worker_lost | divergence.
    pub errors: Family<Labels, Counter>,
    pub run_failed: FloatGauge,
    pub run_finished: FloatGauge,
}

/// `scipad_worker_*`: one trainer process.
pub struct WorkerMetrics {
    pub rank: FloatGauge,
    pub world_size: FloatGauge,
    pub steps: Counter,
    pub step: FloatGauge,
    pub total_steps: FloatGauge,
    pub images: Counter,
    pub images_per_second: FloatGauge,
    /// term = total | photometric | smoothness, of the last step.
    pub loss: Family<Labels, FloatGauge>,
    pub learning_rate: FloatGauge,
    pub step_seconds: Histogram,
    /// Waiting for the next batch (the loader threads or the decode workers fell behind).
    pub data_wait_seconds: Histogram,
    pub allreduce_seconds: Histogram,
    pub allreduce_bytes: Counter,
    pub checkpoint_upload_seconds: Histogram,
    pub checkpoints: Counter,
    /// kind = train | rpc | checkpoint | data.
    pub errors: Family<Labels, Counter>,
}

/// `scipad_eval_*`: the evaluation service (`scipad-eval watch`).
pub struct EvalMetrics {
    pub polls: Counter,
    pub evaluated: Counter,
    pub already_evaluated: FloatGauge,
    pub skipped: Counter,
    pub lost_race: Counter,
    pub deleted: Counter,
    pub download_seconds: Histogram,
    pub evaluate_seconds: Histogram,
    pub upload_seconds: Histogram,
    /// Per run: the last step evaluated by this process.
    pub last_step: Family<Labels, FloatGauge>,
    /// run and metric (`eigen/abs_rel`, `odom/ate_m`, ...): the latest evaluated values.
    pub metric: Family<Labels, FloatGauge>,
    /// kind = corrupt | store | evaluate.
    pub errors: Family<Labels, Counter>,
}

static COORDINATOR: LazyLock<CoordinatorMetrics> = LazyLock::new(|| {
    with_registry(|r| {
        let r = r.sub_registry_with_prefix("scipad_coord");
        CoordinatorMetrics {
            workers_expected: gauge(
                r,
                "workers_expected",
                "Workers the run waits for (--workers)",
            ),
            workers_joined: gauge(r, "workers_joined", "Workers that have joined"),
            worker_up: gauge_family(
                r,
                "worker_up",
                "1 while the rank's heartbeats arrive in time, else 0",
            ),
            worker_heartbeat_age: gauge_family(
                r,
                "worker_heartbeat_age_seconds",
                "Seconds since the rank's last heartbeat",
            ),
            worker_images_per_second: gauge_family(
                r,
                "worker_images_per_second",
                "The rank's throughput in its last committed step",
            ),
            worker_last_step: gauge_family(
                r,
                "worker_last_step",
                "The last step the rank committed",
            ),
            steps_committed: counter(
                r,
                "steps_committed",
                "Steps committed by every rank (this coordinator)",
            ),
            committed_step: gauge(
                r,
                "committed_step",
                "The run's last committed step (counting resumed steps)",
            ),
            total_steps: gauge(r, "total_steps", "Steps the run trains for"),
            epoch: gauge(r, "epoch", "Epoch of the last committed step"),
            images_per_second: gauge(
                r,
                "images_per_second",
                "Snippets per second over all ranks in the last committed step",
            ),
            images: counter(r, "images", "Snippets trained on, all ranks"),
            loss: gauge_family(
                r,
                "loss",
                "Loss of the last committed step, mean over the ranks, by term",
            ),
            step_seconds: histogram(
                r,
                "step_seconds",
                "Slowest rank's step time (data wait, compute, all-reduce, checkpoint)",
            ),
            allreduce_seconds: histogram(
                r,
                "allreduce_seconds",
                "Slowest rank's all-reduce time per step",
            ),
            allreduce_last: gauge(
                r,
                "allreduce_last_seconds",
                "Slowest rank's all-reduce time in the last committed step",
            ),
            data_wait_seconds: histogram(
                r,
                "data_wait_seconds",
                "Longest wait for a batch (loader or decode workers) per step",
            ),
            data_wait_last: gauge(
                r,
                "data_wait_last_seconds",
                "Longest wait for a batch in the last committed step",
            ),
            rpc_requests: counter_family(
                r,
                "rpc_requests",
                "gRPC requests served, by method and status code",
            ),
            rpc_seconds: {
                let f = Family::<Labels, Histogram>::new_with_constructor(
                    seconds_histogram as fn() -> Histogram,
                );
                r.register(
                    "rpc_seconds",
                    "gRPC handler time by method (Commit waits for every rank)",
                    f.clone(),
                );
                f
            },
            errors: counter_family(r, "errors", "Errors by kind"),
            run_failed: gauge(r, "run_failed", "1 once the run has failed"),
            run_finished: gauge(r, "run_finished", "1 once the last step is committed"),
        }
    })
});

static WORKER: LazyLock<WorkerMetrics> = LazyLock::new(|| {
    with_registry(|r| {
        let r = r.sub_registry_with_prefix("scipad_worker");
        WorkerMetrics {
            rank: gauge(
                r,
                "rank",
                "This worker's rank (-1 before joining or when training alone)",
            ),
            world_size: gauge(
                r,
                "world_size",
                "Workers in the run (1 when training alone)",
            ),
            steps: counter(r, "steps", "Steps this process applied"),
            step: gauge(r, "step", "The last step applied (counting resumed steps)"),
            total_steps: gauge(r, "total_steps", "Steps the run trains for"),
            images: counter(r, "images", "Snippets this process trained on"),
            images_per_second: gauge(
                r,
                "images_per_second",
                "This process's throughput in its last step",
            ),
            loss: gauge_family(r, "loss", "This replica's loss in its last step, by term"),
            learning_rate: gauge(r, "learning_rate", "Learning rate of the last step"),
            step_seconds: histogram(
                r,
                "step_seconds",
                "Wall time per step (data wait, compute, all-reduce, checkpoint)",
            ),
            data_wait_seconds: histogram(
                r,
                "data_wait_seconds",
                "Time waiting for the next batch (loader threads or decode workers)",
            ),
            allreduce_seconds: histogram(r, "allreduce_seconds", "Ring all-reduce time per step"),
            allreduce_bytes: counter(
                r,
                "allreduce_sent_bytes",
                "Bytes this rank sent in all-reduces",
            ),
            checkpoint_upload_seconds: histogram(
                r,
                "checkpoint_upload_seconds",
                "Time to write one checkpoint to the store (all parts and the manifest)",
            ),
            checkpoints: counter(r, "checkpoints", "Checkpoints this process wrote"),
            errors: counter_family(r, "errors", "Errors by kind"),
        }
    })
});

static EVAL: LazyLock<EvalMetrics> = LazyLock::new(|| {
    with_registry(|r| {
        let r = r.sub_registry_with_prefix("scipad_eval");
        EvalMetrics {
            polls: counter(r, "polls", "Store polls"),
            evaluated: counter(
                r,
                "checkpoints_evaluated",
                "Checkpoints evaluated and recorded by this process",
            ),
            already_evaluated: gauge(
                r,
                "already_evaluated",
                "Checkpoints found already evaluated in the last poll",
            ),
            skipped: counter(
                r,
                "checkpoints_skipped",
                "Checkpoints skipped because they do not verify",
            ),
            lost_race: counter(
                r,
                "lost_races",
                "Checkpoints another watcher recorded first",
            ),
            deleted: counter(
                r,
                "retention_deleted",
                "Checkpoints deleted by best-N retention",
            ),
            download_seconds: histogram(
                r,
                "download_seconds",
                "Time to download and verify one checkpoint",
            ),
            evaluate_seconds: histogram(
                r,
                "evaluate_seconds",
                "Time to evaluate one checkpoint (inference and scoring, report)",
            ),
            upload_seconds: histogram(
                r,
                "upload_seconds",
                "Time to write one checkpoint's results, report files and index entry",
            ),
            last_step: gauge_family(r, "last_step", "The last step evaluated, by run"),
            metric: gauge_family(
                r,
                "metric",
                "Latest evaluated value by run and metric (eigen/abs_rel, odom/ate_m, ...)",
            ),
            errors: counter_family(r, "errors", "Errors by kind"),
        }
    })
});

/// The coordinator's metrics (registered on first use).
pub fn coordinator() -> &'static CoordinatorMetrics {
    &COORDINATOR
}

/// The worker's metrics (registered on first use).
pub fn worker() -> &'static WorkerMetrics {
    &WORKER
}

/// The evaluation service's metrics (registered on first use).
pub fn eval() -> &'static EvalMetrics {
    &EVAL
}

impl CoordinatorMetrics {
    pub fn rank(&self, family: &Family<Labels, FloatGauge>, rank: usize) -> FloatGauge {
        family
            .get_or_create(&labels([("rank", &rank.to_string())]))
            .clone()
    }

    pub fn set_loss(&self, total: f64, photometric: f64, smoothness: f64) {
        set_loss(&self.loss, total, photometric, smoothness);
    }

    pub fn error(&self, kind: &str) {
        self.errors.get_or_create(&labels([("kind", kind)])).inc();
    }

    /// One served RPC: its method, its status code (tonic's name: `Ok`, `Aborted`, ...) and its time.
    pub fn rpc(&self, method: &str, code: &str, seconds: f64) {
        self.rpc_requests
            .get_or_create(&labels([("method", method), ("code", code)]))
            .inc();
        self.rpc_seconds
            .get_or_create(&labels([("method", method)]))
            .observe(seconds);
        if code != "Ok" {
            self.error("rpc");
        }
    }
}

impl WorkerMetrics {
    pub fn set_loss(&self, total: f64, photometric: f64, smoothness: f64) {
        set_loss(&self.loss, total, photometric, smoothness);
    }

    pub fn error(&self, kind: &str) {
        self.errors.get_or_create(&labels([("kind", kind)])).inc();
    }
}

impl EvalMetrics {
    pub fn error(&self, kind: &str) {
        self.errors.get_or_create(&labels([("kind", kind)])).inc();
    }

    pub fn set_metric(&self, run: &str, metric: &str, value: f64) {
        self.metric
            .get_or_create(&labels([("run", run), ("metric", metric)]))
            .set(value);
    }

    pub fn set_last_step(&self, run: &str, step: u64) {
        self.last_step
            .get_or_create(&labels([("run", run)]))
            .set(step as f64);
    }
}

fn set_loss(family: &Family<Labels, FloatGauge>, total: f64, photometric: f64, smoothness: f64) {
    for (term, v) in [
        ("total", total),
        ("photometric", photometric),
        ("smoothness", smoothness),
    ] {
        family.get_or_create(&labels([("term", term)])).set(v);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::exposition::parse;

    #[test]
    fn the_encoded_registry_parses_and_holds_what_was_recorded() {
        let w = worker();
        w.steps.inc_by(3);
        w.set_loss(0.25, 0.2, 0.05);
        w.step_seconds.observe(0.5);
        w.error("rpc");
        let text = encode();
        let m = parse(&text).unwrap_or_else(|e| panic!("{e}\n{text}"));
        assert!(m.value("scipad_worker_steps_total", &[]).unwrap() >= 3.0);
        assert_eq!(
            m.value("scipad_worker_loss", &[("term", "photometric")]),
            Some(0.2)
        );
        assert_eq!(
            m.family_type("scipad_worker_step_seconds"),
            Some("histogram")
        );
        assert!(m.value("scipad_worker_step_seconds_count", &[]).unwrap() >= 1.0);
        assert!(
            m.value("scipad_worker_step_seconds_bucket", &[("le", "+Inf")])
                .unwrap()
                >= 1.0
        );
        assert!(
            m.value("scipad_worker_errors_total", &[("kind", "rpc")])
                .unwrap()
                >= 1.0
        );
        assert_eq!(m.family_type("scipad_worker_steps_total"), Some("counter"));
        assert_eq!(m.family_type("scipad_worker_loss"), Some("gauge"));
    }
}
