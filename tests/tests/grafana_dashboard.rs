//! The Grafana dashboard in k8s/grafana queries only metrics the processes export: every
//! `vlngpt_*` name in a panel's PromQL is registered by the replay, learner or actor
//! metrics (histograms by their `_bucket`/`_sum`/`_count` series), and each process has
//! panels.

use std::collections::BTreeSet;

fn exported() -> BTreeSet<String> {
    let registries = [
        vlngpt_replay::metrics::ReplayMetrics::new("replay-0").registry,
        vlngpt_learner::metrics::LearnerMetrics::new().registry,
        vlngpt_actor::metrics::ActorMetrics::new("actor-0").registry,
    ];
    let mut names = BTreeSet::new();
    for r in registries {
        for family in r.gather() {
            let name = family.name().to_string();
            if family.get_field_type() == prometheus::proto::MetricType::HISTOGRAM {
                for suffix in ["_bucket", "_sum", "_count"] {
                    names.insert(format!("{name}{suffix}"));
                }
            } else {
                names.insert(name);
            }
        }
    }
    names
}

#[test]
fn every_dashboard_query_names_an_exported_metric() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../k8s/grafana/vlngpt-dashboard.json");
    let text = std::fs::read_to_string(path).expect("dashboard");
    let dashboard: serde_json::Value = serde_json::from_str(&text).expect("the dashboard is JSON");
    let exported = exported();
    let mut used = BTreeSet::new();
    let mut queries = 0;
    for panel in dashboard["panels"].as_array().expect("panels") {
        for target in panel["targets"].as_array().into_iter().flatten() {
            let expr = target["expr"].as_str().expect("expr");
            queries += 1;
            let mut names = 0;
            for token in expr.split(|c: char| !(c.is_ascii_alphanumeric() || c == '_')) {
                if token.starts_with("vlngpt_") {
                    names += 1;
                    assert!(
                        exported.contains(token),
                        "panel '{}' queries {token}, which no process exports",
                        panel["title"]
                    );
                    used.insert(token.to_string());
                }
            }
            assert!(names > 0, "panel '{}': query {expr} names no vlngpt metric", panel["title"]);
        }
    }
    assert!(queries >= 15, "{queries} queries");
    for process in ["vlngpt_replay_", "vlngpt_learner_", "vlngpt_actor_"] {
        assert!(used.iter().any(|u| u.starts_with(process)), "no panel for {process}*");
    }
}
