//! The coordinator's HTTP routes (`scipad-coord --metrics ADDR`): the status page at `/`,
//! `/metrics`, `/healthz`, and `/eval/<step>/<file>` (the evaluation service's report files,
//! read from the run's store, so the page's depth maps and trajectory plots come from the same
//! server and nothing external is loaded).
//!
//! The page and `/metrics` are computed from one look at the coordinator's state each time,
//! so a page and a scrape taken after the run has ended show the same numbers.

use std::sync::Arc;

use axum::extract::{Path, State};
use axum::http::header::CONTENT_TYPE;
use axum::http::{StatusCode, Uri};
use axum::response::{Html, IntoResponse, Response};
use axum::routing::get;
use axum::Router;
use object_store::path::Path as StorePath;
use object_store::ObjectStoreExt;
use scipad_store::layout::{eval_key, EVAL_RESULTS};
use scipad_store::BlockingStore;
use scipad_telemetry::status::{render, EvalImage, EvalView};

use crate::coordinator::Shared;

/// Seconds between the page's automatic reloads unless `?refresh=N` says otherwise.
const DEFAULT_REFRESH: u32 = 5;

pub(crate) fn router(shared: Arc<Shared>) -> Router {
    Router::new()
        .route("/", get(page))
        .route("/metrics", get(metrics))
        .route("/healthz", get(|| async { "ok\n" }))
        .route("/eval/{step}/{file}", get(eval_file))
        .with_state(shared)
}

async fn metrics(State(shared): State<Arc<Shared>>) -> Response {
    // Health and heartbeat ages are computed when asked.
    let _ = shared.snapshot();
    scipad_telemetry::http::metrics_response()
}

/// `?refresh=N` (0: no reload).
fn refresh_of(uri: &Uri) -> u32 {
    uri.query()
        .into_iter()
        .flat_map(|q| q.split('&'))
        .find_map(|kv| kv.strip_prefix("refresh="))
        .and_then(|v| v.parse().ok())
        .unwrap_or(DEFAULT_REFRESH)
}

async fn page(State(shared): State<Arc<Shared>>, uri: Uri) -> Html<String> {
    let mut snap = shared.snapshot();
    if let Some(store) = shared.eval_store.clone() {
        let run = shared.run.clone();
        // The store's calls block: keep them off the server's threads.
        let view = tokio::task::spawn_blocking(move || eval_view(&store, &run)).await;
        match view {
            Ok(Ok(v)) => snap.eval = v,
            Ok(Err(e)) => snap.eval_error = Some(e),
            Err(e) => snap.eval_error = Some(format!("reading the evaluation failed: {e}")),
        }
    }
    Html(render(&snap, refresh_of(&uri)))
}

/// The latest evaluated checkpoint of `run`: the index for the history, its `results.json`
/// for the metrics and the report files.
pub fn eval_view(store: &BlockingStore, run: &str) -> Result<Option<EvalView>, String> {
    let Some(index) = store.read_eval_index(run).map_err(|e| e.to_string())? else {
        return Ok(None);
    };
    let Some((&step, entry)) = index.results.iter().next_back() else {
        return Ok(None);
    };
    let result = store
        .read_eval_result(run, step)
        .map_err(|e| e.to_string())?
        .ok_or_else(|| {
            format!(
                "{}: the index lists step {step}, but it has no {EVAL_RESULTS}",
                store
                    .store()
                    .location(&scipad_store::layout::eval_index_key(run))
            )
        })?;
    let mut files: Vec<String> = result.details["files"]
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|v| v.as_str().map(str::to_string))
                .collect()
        })
        .unwrap_or_default();
    files.sort();
    let url = |f: &str| format!("/eval/{step}/{f}");
    let depth_maps = files
        .iter()
        .filter(|f| f.starts_with("report_depth_") && f.ends_with(".png"))
        .map(|f| EvalImage {
            url: url(f),
            caption: f
                .trim_start_matches("report_depth_")
                .trim_end_matches(".png")
                .replace('_', " "),
        })
        .collect();
    let trajectories = files
        .iter()
        .filter(|f| f.starts_with("report_traj_") && f.ends_with(".svg"))
        .map(|f| EvalImage {
            url: url(f),
            caption: f
                .trim_start_matches("report_traj_")
                .trim_end_matches(".svg")
                .replace('_', " "),
        })
        .collect();
    Ok(Some(EvalView {
        run: run.to_string(),
        step,
        created: entry.created.clone(),
        metrics: result.metrics.clone(),
        history: index
            .results
            .iter()
            .map(|(&s, e)| (s, e.metrics.clone()))
            .collect(),
        depth_maps,
        trajectories,
        report_url: files
            .iter()
            .any(|f| f == "report.html")
            .then(|| url("report.html")),
    }))
}

fn content_type(file: &str) -> &'static str {
    match file.rsplit('.').next() {
        Some("png") => "image/png",
        Some("svg") => "image/svg+xml",
        Some("html") => "text/html; charset=utf-8",
        Some("json") => "application/json",
        Some("md") | Some("txt") => "text/plain; charset=utf-8",
        _ => "application/octet-stream",
    }
}

/// A file the evaluation service wrote next to a checkpoint.
async fn eval_file(
    State(shared): State<Arc<Shared>>,
    Path((step, file)): Path<(String, String)>,
) -> Response {
    let Ok(step) = step.parse::<u64>() else {
        return (StatusCode::BAD_REQUEST, "the step is not a number\n").into_response();
    };
    let plain = !file.is_empty()
        && !file.starts_with('.')
        && file
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.'));
    if !plain {
        return (StatusCode::BAD_REQUEST, "not an evaluation file name\n").into_response();
    }
    let Some(store) = shared.eval_store.clone() else {
        return (StatusCode::NOT_FOUND, "no store\n").into_response();
    };
    let key = eval_key(&shared.run, step, &file);
    let fetched = tokio::task::spawn_blocking(move || {
        store.run(move |s| async move {
            let path = StorePath::from(key.as_str());
            let got = match s.object_store().get(&path).await {
                Ok(g) => g,
                Err(object_store::Error::NotFound { .. }) => return Ok(None),
                Err(e) => {
                    return Err(scipad_store::StoreError::Request {
                        location: s.location(&key),
                        source: e,
                    })
                }
            };
            got.bytes()
                .await
                .map(Some)
                .map_err(|e| scipad_store::StoreError::Request {
                    location: s.location(&key),
                    source: e,
                })
        })
    })
    .await;
    match fetched {
        Ok(Ok(Some(bytes))) => ([(CONTENT_TYPE, content_type(&file))], bytes).into_response(),
        Ok(Ok(None)) => (StatusCode::NOT_FOUND, "no such evaluation file\n").into_response(),
        Ok(Err(e)) => (StatusCode::BAD_GATEWAY, format!("{e}\n")).into_response(),
        Err(e) => (StatusCode::INTERNAL_SERVER_ERROR, format!("{e}\n")).into_response(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn refresh_comes_from_the_query() {
        let u: Uri = "/?refresh=0".parse().unwrap();
        assert_eq!(refresh_of(&u), 0);
        let u: Uri = "/?a=1&refresh=12".parse().unwrap();
        assert_eq!(refresh_of(&u), 12);
        assert_eq!(refresh_of(&"/".parse().unwrap()), DEFAULT_REFRESH);
    }

    #[test]
    fn report_files_have_their_content_types() {
        assert_eq!(content_type("report_depth_00_pred.png"), "image/png");
        assert_eq!(content_type("report_traj_00_09.svg"), "image/svg+xml");
        assert_eq!(content_type("x.bin"), "application/octet-stream");
    }
}
