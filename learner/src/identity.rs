//! The identities a checkpoint records of what it was trained on (data source, split,
//! feature store) and the rule by which a later run's match.

use vlngpt_common::dataset::NavData;
use vlngpt_common::features::FeatureStore;
use vlngpt_common::fingerprint::Fnv1a;

/// Identity of a data source for checkpoints: its name and a hash of its task paths.
pub fn data_identity(data: &NavData) -> String {
    let mut h = Fnv1a::new();
    for (split, paths) in &data.splits {
        h.field(split.as_bytes()).field(&serde_json::to_vec(paths).unwrap_or_default());
    }
    format!("{} tasks:{:016x}", data.name, h.finish())
}

/// Identity of one split's task data (the source's name and a hash of that split's
/// paths): what an evaluation of the split was made on, so two evaluations pair only when
/// their episodes are the same, whatever else differs between the data sources.
pub fn split_identity(data: &NavData, split: &str) -> String {
    let mut h = Fnv1a::new();
    h.field(split.as_bytes()).field(&serde_json::to_vec(&data.splits.get(split)).unwrap_or_default());
    format!("{} {split}:{:016x}", data.name, h.finish())
}

/// Identity of a feature store: source, shape and a hash of the content
/// ([`FeatureStore::content_hash`]), so features of the same shape but other values are
/// told apart.
pub fn feature_identity(features: &FeatureStore) -> String {
    let meta = features.metadata();
    let source = meta.get("source").cloned().unwrap_or_else(|| "unknown".into());
    let seed = meta.get("seed").map(|s| format!(" seed {s}")).unwrap_or_default();
    format!("{source}{seed} [36, {}] x {} content {:016x}", features.dim(), features.len(), features.content_hash())
}

/// Whether a checkpoint's feature identity names `current`: equal, or (checkpoints from
/// before identities carried a content hash) equal up to the hash.
pub fn features_match(saved: &str, current: &str) -> bool {
    saved == current
        || (!saved.contains(" content ") && current.rsplit_once(" content ").is_some_and(|(shape, _)| shape == saved))
}
