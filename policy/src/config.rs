//! Policy configuration (serde, mirrored in checkpoints and exports) and its presets.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Shape of the VLN-GPT policy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyConfig {
    /// Transformer layers.
    pub n_layer: i64,
    /// Attention heads.
    pub n_head: i64,
    /// Width of the transformer.
    pub n_embd: i64,
    /// Dropout on embeddings, attention and residuals (GPT-2 style) and in f_SAP.
    pub dropout: f64,
    /// Context length K, in time steps (3 tokens each).
    pub context_steps: i64,
    /// Largest timestep the timestep embedding can represent.
    pub max_timestep: i64,
    /// Width of the instruction embedding.
    pub text_dim: i64,
    /// Width of a view feature.
    pub view_dim: i64,
    /// Repeats of the `[sin h, cos h, sin e, cos e]` angle block.
    pub angle_repeat: i64,
    /// Returns are divided by this before embedding.
    pub return_scale: f64,
    /// Training only: share of view-feature channels dropped per training window, the same
    /// channels in every view and candidate of the window (EnvDrop's environmental dropout:
    /// as if the window came from a house that looks different). 0 turns it off.
    #[serde(default)]
    pub feature_dropout: f64,
    /// What the instruction gates in `x ⊙ o^E` (the default for policies saved without the
    /// field is [`ObservationEmbedding::Feature`], what they were trained with).
    #[serde(default)]
    pub observation_embedding: ObservationEmbedding,
    /// Beyond the paper (opt-in): the number of clause vectors the instruction embedding
    /// holds side by side, which each step's state output attends over to gate the
    /// candidates it scores ([`crate::model::ClauseAttention`]). 0 (the default, and for
    /// policies saved without the field) leaves the paper's scoring as it is.
    #[serde(default)]
    pub clause_attention: i64,
    /// Beyond the paper (opt-in): the number of clause vectors whose cosine with every view
    /// and candidate feature the policy sees ([`crate::model::ClauseMatch`]); the features
    /// must be text vectors in the instruction encoder's space (`objects*`, `captions`).
    /// 0 (the default, and for policies saved without the field) adds nothing.
    #[serde(default)]
    pub clause_match: i64,
    /// Beyond the paper (opt-in): a progress head on each state output that predicts how
    /// far along the path toward the goal the agent stands, a training signal only
    /// ([`crate::model::VlnGpt::progress`]; it never feeds back into the action scores,
    /// so acting is computed exactly as without it). False (the default, and for policies
    /// saved without the field) declares no head.
    #[serde(default)]
    pub progress_head: bool,
}

/// The observation embedding `o^E` of a view (or candidate) that the instruction gates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ObservationEmbedding {
    /// The view feature itself; its direction enters only beside the gated product, so
    /// the instruction cannot select a view by where it points ("turn left").
    #[default]
    Feature,
    /// A learned linear embedding of the view feature and its angle features, as HAMT
    /// embeds an observation (image and orientation together), so `x ⊙ o^E` can gate
    /// direction as well as content.
    FeatureAngle,
}

impl std::str::FromStr for ObservationEmbedding {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, Self::Err> {
        match s {
            "feature" => Ok(Self::Feature),
            "feature-angle" | "feature_angle" => Ok(Self::FeatureAngle),
            other => Err(format!("unknown observation embedding '{other}' (expected feature or feature-angle)")),
        }
    }
}

/// Named presets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Preset {
    /// GPT-2 base as in the paper: 12 layers, 12 heads, 768 wide.
    Paper,
    /// The local-mode default, practical to train on 2 CPU cores.
    Small,
    /// For tests.
    Tiny,
}

impl Preset {
    const ALL: [Self; 3] = [Self::Paper, Self::Small, Self::Tiny];

    /// Its name on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Self::Paper => "paper",
            Self::Small => "small",
            Self::Tiny => "tiny",
        }
    }
}

impl std::str::FromStr for Preset {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, Self::Err> {
        Self::ALL
            .into_iter()
            .find(|p| p.name() == s)
            .ok_or_else(|| format!("unknown preset '{s}' (expected paper, small or tiny)"))
    }
}

impl PolicyConfig {
    /// A preset for the given input widths.
    pub fn preset(preset: Preset, text_dim: i64, view_dim: i64) -> Self {
        let (n_layer, n_head, n_embd, dropout) = match preset {
            Preset::Paper => (12, 12, 768, 0.1),
            Preset::Small => (4, 4, 256, 0.1),
            Preset::Tiny => (2, 2, 64, 0.0),
        };
        Self {
            n_layer,
            n_head,
            n_embd,
            dropout,
            context_steps: 16,
            max_timestep: 64,
            text_dim,
            view_dim,
            angle_repeat: 4,
            // conditioning returns are outcomes in [0, 1] (vlngpt_common::returns)
            return_scale: 1.0,
            feature_dropout: 0.0,
            observation_embedding: ObservationEmbedding::FeatureAngle,
            clause_attention: 0,
            clause_match: 0,
            progress_head: false,
        }
    }

    /// Width of one angle feature.
    pub fn angle_dim(&self) -> i64 {
        4 * self.angle_repeat
    }

    /// Width of a fused view with its angles (`x ⊙ o^E` ⊕ angle; `o^E` has the view
    /// feature's width, and `x` is projected to it when the widths differ).
    pub fn view_in(&self) -> i64 {
        self.view_dim + self.angle_dim()
    }

    /// Checks the shape is usable.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: &str| Err(Error::invalid("<policy config>", m.to_string()));
        if self.n_layer < 1 || self.n_head < 1 || self.n_embd < 1 || self.context_steps < 1 || self.max_timestep < 1 {
            return bad("n_layer, n_head, n_embd, context_steps and max_timestep must be positive");
        }
        if self.n_embd % self.n_head != 0 {
            return bad("n_embd must be a multiple of n_head");
        }
        if !(0.0..1.0).contains(&self.dropout) || !(0.0..1.0).contains(&self.feature_dropout) {
            return bad("dropout and feature_dropout must be in [0, 1)");
        }
        if self.text_dim < 1 || self.view_dim < 1 || self.angle_repeat < 1 || self.return_scale <= 0.0 {
            return bad("text_dim, view_dim, angle_repeat and return_scale must be positive");
        }
        if self.clause_attention < 0 || (self.clause_attention > 0 && self.text_dim % self.clause_attention != 0) {
            return bad("clause_attention must be 0 or a number of clauses that divides text_dim");
        }
        if self.clause_match < 0 || (self.clause_match > 0 && self.text_dim != self.clause_match * self.view_dim) {
            return bad("clause_match must be 0 or a number of clauses of the view feature's width each (text_dim = clause_match × view_dim)");
        }
        Ok(())
    }
}
