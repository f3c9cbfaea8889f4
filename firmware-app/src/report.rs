//! What `endo-edge run` publishes and writes about itself: the status message and the JSON
//! statistics. The printed summaries are the `Display` of each crate's report.

use endo_core::stats::PipelineReport;
use endo_graph::prelude::TrackerCounters;
use endo_map::{MapCounters, MapState};
use endo_net::publisher::{PublishReport, Publisher};
use std::sync::atomic::{AtomicU64, Ordering};

fn get(a: &AtomicU64) -> u64 {
    a.load(Ordering::Relaxed)
}

fn ms(us: u64) -> f64 {
    us as f64 / 1000.0
}

/// The tracker's counters as JSON (in the status message and `--stats-json`).
pub fn tracking_json(t: &TrackerCounters) -> serde_json::Value {
    serde_json::json!({
        "tracked": get(&t.tracked),
        "lost": get(&t.lost),
        "keyframes": get(&t.keyframes),
        "recoveries": get(&t.recoveries),
        "segments": get(&t.segments),
        "fallbacks": get(&t.fallbacks),
        "keyframe_reasons": t.keyframe_reasons.counts().iter().map(|(name, n)| (name.to_string(), serde_json::json!(n))).collect::<serde_json::Map<_, _>>(),
    })
}

/// What the status message reports besides the pipeline: each part that runs.
pub struct StatusParts<'a> {
    /// The tracker's counters, when odometry runs.
    pub tracking: Option<&'a TrackerCounters>,
    /// The zenoh publisher, when it runs.
    pub publisher: Option<&'a Publisher>,
    /// The mapper's counters, when the map is built.
    pub map: Option<&'a MapCounters>,
    /// The OpenIGTLink server's figures, when it runs.
    pub igtl: Option<&'a endo_igtl::IgtlReport>,
}

/// The status message published once a period on `endo/<device>/status`
/// (`docs/zenoh-protocol.md`) and as the text of the OpenIGTLink `STATUS`.
pub fn status_json(
    device: &str,
    r: &PipelineReport,
    fps: f64,
    state: &str,
    parts: &StatusParts<'_>,
) -> serde_json::Value {
    let last = r.stages.last();
    let stages: serde_json::Map<String, serde_json::Value> = r
        .stages
        .iter()
        .map(|s| {
            (
                s.name.clone(),
                serde_json::json!({
                    "stage_p50_ms": ms(s.latency_us.p50), "stage_p99_ms": ms(s.latency_us.p99),
                    "since_capture_p50_ms": ms(s.since_capture_us.p50), "since_capture_p99_ms": ms(s.since_capture_us.p99),
                }),
            )
        })
        .collect();
    let drops: serde_json::Map<String, serde_json::Value> =
        r.rings.iter().map(|g| (g.name.clone(), serde_json::json!(g.overwritten + g.dropped_newest))).collect();
    serde_json::json!({
        "device": device,
        "uptime_s": r.duration_s,
        "frames": r.completed,
        "fps": fps,
        "source": r.source,
        "latency_ms": {
            "capture_to_end_p50": last.map_or(0.0, |s| ms(s.since_capture_us.p50)),
            "capture_to_end_p99": last.map_or(0.0, |s| ms(s.since_capture_us.p99)),
            "stages": stages,
        },
        "drops": { "total": r.dropped_total, "rings": drops },
        "tracking": {
            "state": state,
            "counters": parts.tracking.map(tracking_json),
        },
        "map": parts.map.map(|m| serde_json::json!({
            "fused": get(&m.fused), "skipped": get(&m.skipped), "chunks": get(&m.chunks),
            "vertices": get(&m.vertices), "blocks": get(&m.blocks),
        })),
        "enhancer": parts.map.filter(|m| m.refining.load(std::sync::atomic::Ordering::Relaxed)).map(|m| serde_json::json!({
            "queued": get(&m.sr_queued), "refined": get(&m.sr_applied), "skipped": get(&m.sr_skipped),
            "unused": get(&m.sr_unused), "failed": get(&m.sr_failed), "last_ms": get(&m.sr_last_us) as f64 / 1e3,
        })),
        "publish": parts.publisher.map(|p| p.report()),
        "network": parts.publisher.map(|p| serde_json::json!({ "peers": p.peers(), "routers": p.routers(), "state": p.network() })),
        "igtl": parts.igtl,
    })
}

/// `--stats-json`: the pipeline's report with the tracker's, the map's and the publisher's.
pub fn stats_json(
    report: &PipelineReport,
    tracking: Option<&TrackerCounters>,
    map: Option<&MapState>,
    publish: Option<&PublishReport>,
    igtl: Option<&endo_igtl::IgtlReport>,
    viewer: Option<&endo_viewer::ViewerReport>,
    foxglove: Option<&endo_viewer::foxglove::FoxgloveReport>,
) -> serde_json::Result<serde_json::Value> {
    let mut value = serde_json::to_value(report)?;
    if let Some(obj) = value.as_object_mut() {
        if let Some(t) = tracking {
            obj.insert("tracking".into(), tracking_json(t));
        }
        if let Some(m) = map {
            obj.insert("map".into(), serde_json::to_value(&m.report)?);
        }
        if let Some(p) = publish {
            obj.insert("publish".into(), serde_json::to_value(p)?);
        }
        if let Some(i) = igtl {
            obj.insert("igtl".into(), serde_json::to_value(i)?);
        }
        if let Some(v) = viewer {
            obj.insert("viewer".into(), serde_json::to_value(v)?);
        }
        if let Some(f) = foxglove {
            obj.insert("foxglove".into(), serde_json::to_value(f)?);
        }
        let (lowered, failed) = endo_core::priority::background_threads();
        obj.insert(
            "background_threads".into(),
            serde_json::json!({
                "nice": endo_core::priority::background_nice(),
                "keyframe_work": if endo_core::priority::keyframe_idle() { "idle" } else { "nice" },
                "lowered": lowered,
                "idle": endo_core::priority::idle_threads(),
                "batch": endo_core::priority::batch_threads(),
                "failed": failed,
            }),
        );
    }
    Ok(value)
}
