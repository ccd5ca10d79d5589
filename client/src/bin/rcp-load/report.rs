//! Merges the clients' results into one report: a text table and a JSON document.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use hdrhistogram::Histogram;
use serde_json::{Value, json};

use crate::runner::{ClientResult, Hists, Plan};

/// Percentiles reported for every histogram.
pub const QUANTILES: [(f64, &str); 4] =
    [(0.5, "p50"), (0.9, "p90"), (0.99, "p99"), (0.999, "p99.9")];

/// The whole run, merged over clients.
pub struct Report {
    pub scheduled: u64,
    pub sent: u64,
    pub answered: u64,
    pub ok: u64,
    /// [`ClientResult::starts_agreed`], summed.
    pub starts_agreed: u64,
    /// [`ClientResult::cut_doubted`], summed.
    pub cut_doubted: u64,
    pub timeouts: u64,
    pub errors: BTreeMap<String, u64>,
    pub failed_clients: Vec<(usize, String)>,
    pub hists: Hists,
    /// Per-client ok counts and p50/p99 latency, to show fairness between clients.
    pub per_client: Vec<(usize, u64, u64, f64, f64)>,
    pub window_s: f64,
}

impl Report {
    pub fn merge(results: &[ClientResult], window_s: f64) -> Report {
        let mut r = Report {
            scheduled: 0,
            sent: 0,
            answered: 0,
            ok: 0,
            starts_agreed: 0,
            cut_doubted: 0,
            timeouts: 0,
            errors: BTreeMap::new(),
            failed_clients: Vec::new(),
            hists: Hists::new(),
            per_client: Vec::new(),
            window_s,
        };
        for c in results {
            if let Some(why) = &c.failed {
                r.failed_clients.push((c.client, why.clone()));
                continue;
            }
            r.scheduled += c.scheduled;
            r.sent += c.sent;
            r.answered += c.answered;
            r.ok += c.ok;
            r.starts_agreed += c.starts_agreed;
            r.cut_doubted += c.cut_doubted;
            r.timeouts += c.timeouts;
            for (k, v) in &c.errors {
                *r.errors.entry(k.clone()).or_default() += v;
            }
            r.hists.add(&c.hists);
            r.per_client.push((
                c.client,
                c.sent,
                c.ok,
                us(c.hists.latency.value_at_quantile(0.5)),
                us(c.hists.latency.value_at_quantile(0.99)),
            ));
        }
        r
    }

    pub fn throughput(&self) -> f64 {
        self.ok as f64 / self.window_s
    }

    pub fn table(&self, plan: &Plan, workload: &str) -> String {
        let mut s = String::new();
        let mode = if plan.rate > 0.0 {
            format!("open loop, {} req/s per client", plan.rate)
        } else {
            "closed loop".to_string()
        };
        let _ = writeln!(
            s,
            "rcp-load: {} client thread(s), {mode}, task {} iters {}{}, {workload}",
            plan.clients,
            plan.task.name(),
            plan.iterations,
            if plan.refinement == rcp_client::Refinement::Skip {
                " (no refinement)"
            } else {
                ""
            }
        );
        let _ = writeln!(
            s,
            "window {:.1} s after {:.1} s warm-up",
            self.window_s,
            plan.warmup.as_secs_f64()
        );
        for (client, why) in &self.failed_clients {
            let _ = writeln!(s, "client {client} could not run: {why}");
        }
        let _ = writeln!(
            s,
            "sent {}  answered {}  ok {}  timeouts {}  throughput {:.1} ok/s",
            self.sent,
            self.answered,
            self.ok,
            self.timeouts,
            self.throughput()
        );
        if plan.task == rcp_proto::Task::Pose {
            let _ = writeln!(
                s,
                "poses answered by two agreeing starts, without the search: {} of {} ok",
                self.starts_agreed, self.ok
            );
            let _ = writeln!(
                s,
                "poses whose answer still breaks the crops' cut (cut doubted): {} of {} ok",
                self.cut_doubted, self.ok
            );
        }
        if plan.rate > 0.0 && self.scheduled > self.sent {
            let _ = writeln!(
                s,
                "behind schedule: {} of {} scheduled sends never left before the window closed",
                self.scheduled - self.sent,
                self.scheduled
            );
        }
        if self.errors.is_empty() {
            let _ = writeln!(s, "errors: none");
        } else {
            let list: Vec<String> = self
                .errors
                .iter()
                .map(|(k, v)| format!("{k} {v}"))
                .collect();
            let _ = writeln!(s, "errors: {}", list.join(", "));
        }
        let _ = writeln!(
            s,
            "{:<14} {:>10} {:>10} {:>10} {:>10} {:>10} {:>10}",
            "us (ok only)", "p50", "p90", "p99", "p99.9", "max", "mean"
        );
        for (name, h) in self.named_hists() {
            if h.is_empty() {
                let _ = writeln!(s, "{name:<14} (no ok responses)");
                continue;
            }
            let mut row = format!("{name:<14}");
            for (q, _) in QUANTILES {
                let _ = write!(row, " {:>10.1}", us(h.value_at_quantile(q)));
            }
            let _ = write!(row, " {:>10.1} {:>10.1}", us(h.max()), h.mean() / 1e3);
            let _ = writeln!(s, "{row}");
        }
        if self.per_client.len() > 1 {
            for (client, sent, ok, p50, p99) in &self.per_client {
                let _ = writeln!(
                    s,
                    "client {client}: sent {sent} ok {ok} latency p50 {p50:.1} us p99 {p99:.1} us"
                );
            }
        }
        s
    }

    pub fn named_hists(&self) -> [(&'static str, &Histogram<u64>); 7] {
        let h = &self.hists;
        [
            ("latency", &h.latency),
            ("round_trip", &h.round_trip),
            ("server_total", &h.server_total),
            ("server_queue", &h.server_queue),
            ("server_model", &h.server_model),
            ("transport", &h.transport),
            ("client_write", &h.client_write),
        ]
    }

    pub fn json(&self, plan: &Plan, service: &str, workload: &str, daemon: Value) -> Value {
        let mut hists = serde_json::Map::new();
        for (name, h) in self.named_hists() {
            hists.insert(name.to_string(), hist_json(h));
        }
        let per_client: Vec<Value> = self
            .per_client
            .iter()
            .map(|(client, sent, ok, p50, p99)| {
                json!({"client": client, "sent": sent, "ok": ok,
                       "latency_p50_us": p50, "latency_p99_us": p99})
            })
            .collect();
        json!({
            "service": service,
            "clients": plan.clients,
            "client_kind": "thread, one iceoryx2 node and client port each",
            "rate_per_client": plan.rate,
            "closed_loop": plan.rate <= 0.0,
            "task": plan.task.name(),
            "iterations": plan.iterations,
            "skip_refinement": plan.refinement == rcp_client::Refinement::Skip,
            "workload": workload,
            "warmup_s": plan.warmup.as_secs_f64(),
            "window_s": self.window_s,
            "scheduled": self.scheduled,
            "sent": self.sent,
            "answered": self.answered,
            "ok": self.ok,
            "starts_agreed": self.starts_agreed,
            "cut_doubted": self.cut_doubted,
            "timeouts": self.timeouts,
            "errors_by_code": self.errors,
            "failed_clients": self.failed_clients.iter()
                .map(|(c, why)| json!({"client": c, "error": why})).collect::<Vec<_>>(),
            "throughput_ok_per_s": self.throughput(),
            "latency_us": hists,
            "per_client": per_client,
            "daemon_stats_delta": daemon,
        })
    }
}

fn us(ns: u64) -> f64 {
    ns as f64 / 1e3
}

fn hist_json(h: &Histogram<u64>) -> Value {
    if h.is_empty() {
        return json!({"count": 0});
    }
    let mut m = serde_json::Map::new();
    m.insert("count".into(), json!(h.len()));
    for (q, name) in QUANTILES {
        m.insert(name.into(), json!(us(h.value_at_quantile(q))));
    }
    m.insert("max".into(), json!(us(h.max())));
    m.insert("min".into(), json!(us(h.min())));
    m.insert("mean".into(), json!(h.mean() / 1e3));
    Value::Object(m)
}
