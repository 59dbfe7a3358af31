//! Choosing a text encoder and a device from the command line, shared by the commands that
//! embed instructions or run the policy.

use std::path::PathBuf;

use anyhow::{bail, Context};
use clap::{Args, ValueEnum};
use vlngpt_policy::text::clauses::ClauseEncoder;
use vlngpt_policy::text::hash::HashEncoder;
use vlngpt_policy::text::minilm::{find_model_dir, MiniLmEncoder, Pooling};
use vlngpt_policy::text::precomputed::PrecomputedEncoder;
use vlngpt_policy::text::TextEncoder;

/// Encoder choice.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum EncoderChoice {
    /// `minilm` when the model is installed, else `hash`.
    Auto,
    /// Sentence-BERT all-MiniLM-L6-v2 in libtorch.
    Minilm,
    /// Weight-free hashed bag of words.
    Hash,
    /// Vectors from `--vectors`, keyed by instr_id.
    Precomputed,
}

/// How `minilm` pools its token states into one instruction vector.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PoolingChoice {
    /// What the model directory's sentence-transformers config says (mean for all-MiniLM-L6-v2).
    Model,
    /// The mean over real tokens.
    Mean,
    /// The `[CLS]` token's last hidden state, as the seed paper describes `x_cls`.
    Cls,
}

/// Text encoder arguments.
#[derive(Debug, Clone, Args)]
pub struct EncoderArgs {
    /// Instruction encoder.
    #[arg(long, value_enum, default_value = "auto")]
    pub encoder: EncoderChoice,
    /// sentence-transformers model directory for `minilm` (default: the one installed in .venv).
    #[arg(long, env = "VLNGPT_MINILM_DIR")]
    pub model_dir: Option<PathBuf>,
    /// Width of the `hash` encoder.
    #[arg(long, default_value_t = 384)]
    pub hash_dim: usize,
    /// Vector file for `precomputed` (JSON or safetensors, keyed by instr_id).
    #[arg(long)]
    pub vectors: Option<PathBuf>,
    /// Beyond the seed paper: embed each instruction clause by clause into this many
    /// ordered slots (the clause vectors concatenated), instead of one vector of the whole
    /// instruction (0: off, the paper's).
    #[arg(long, default_value_t = 0)]
    pub instruction_clauses: usize,
    /// Pooling of the `minilm` encoder's token states.
    #[arg(long, value_enum, default_value = "model")]
    pub text_pooling: PoolingChoice,
}

/// Device choice.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum DeviceChoice {
    /// CUDA when available, else CPU.
    Auto,
    /// CPU.
    Cpu,
    /// The first CUDA device.
    Cuda,
}

impl DeviceChoice {
    /// The libtorch device.
    pub fn device(self) -> anyhow::Result<tch::Device> {
        Ok(match self {
            DeviceChoice::Auto => tch::Device::cuda_if_available(),
            DeviceChoice::Cpu => tch::Device::Cpu,
            DeviceChoice::Cuda => {
                if !tch::Cuda::is_available() {
                    bail!("--device cuda: no CUDA device is available");
                }
                tch::Device::Cuda(0)
            }
        })
    }
}

impl EncoderArgs {
    /// Builds the encoder (on the CPU: embeddings are computed once and cached).
    pub fn build(&self) -> anyhow::Result<Box<dyn TextEncoder>> {
        if self.instruction_clauses > 0 && self.encoder == EncoderChoice::Precomputed {
            bail!("--instruction-clauses needs an encoder of texts, not --encoder precomputed (vectors keyed by instr_id)");
        }
        let inner = self.build_inner()?;
        Ok(match self.instruction_clauses {
            0 => inner,
            k => Box::new(ClauseEncoder::new(inner, k)),
        })
    }

    fn build_inner(&self) -> anyhow::Result<Box<dyn TextEncoder>> {
        let minilm = |dir: PathBuf| -> anyhow::Result<Box<dyn TextEncoder>> {
            let encoder =
                MiniLmEncoder::load(&dir, tch::Device::Cpu).with_context(|| format!("loading {}", dir.display()))?;
            Ok(Box::new(match self.text_pooling {
                PoolingChoice::Model => encoder,
                PoolingChoice::Mean => encoder.with_pooling(Pooling::Mean),
                PoolingChoice::Cls => encoder.with_pooling(Pooling::Cls),
            }))
        };
        if self.text_pooling != PoolingChoice::Model
            && !matches!(self.encoder, EncoderChoice::Minilm | EncoderChoice::Auto)
        {
            bail!("--text-pooling applies to the minilm encoder only");
        }
        match self.encoder {
            EncoderChoice::Hash => Ok(Box::new(HashEncoder::new(self.hash_dim))),
            EncoderChoice::Minilm => {
                let dir = self.model_dir.clone().or_else(find_model_dir).context(
                    "the MiniLM model was not found: run scripts/setup.sh, or pass --model-dir, or use --encoder hash",
                )?;
                minilm(dir)
            }
            EncoderChoice::Auto => match self.model_dir.clone().or_else(find_model_dir) {
                Some(dir) => minilm(dir),
                None if self.text_pooling != PoolingChoice::Model => {
                    bail!("--text-pooling needs the MiniLM model, which was not found: run scripts/setup.sh or pass --model-dir")
                }
                None => {
                    tracing::warn!("MiniLM model not found; using the hash encoder");
                    Ok(Box::new(HashEncoder::new(self.hash_dim)))
                }
            },
            EncoderChoice::Precomputed => {
                let path = self.vectors.clone().context("--encoder precomputed needs --vectors FILE")?;
                Ok(Box::new(PrecomputedEncoder::load(&path)?))
            }
        }
    }

    /// The encoder a checkpoint was trained with, from its identity string.
    pub fn from_identity(
        identity: &str,
        model_dir: Option<PathBuf>,
        vectors: Option<PathBuf>,
    ) -> anyhow::Result<Box<dyn TextEncoder>> {
        if let Some((k, inner)) = ClauseEncoder::parse_identity(identity) {
            return Ok(Box::new(ClauseEncoder::new(Self::from_identity(inner, model_dir, vectors)?, k)));
        }
        let (kind, rest) = identity.split_once('-').unwrap_or((identity, ""));
        let mut text_pooling = PoolingChoice::Model;
        let (encoder, hash_dim) = match kind {
            "hash" => (EncoderChoice::Hash, rest.parse().context("hash width")?),
            "minilm" => {
                text_pooling = if rest.starts_with("cls-") { PoolingChoice::Cls } else { PoolingChoice::Mean };
                (EncoderChoice::Minilm, 384)
            }
            "precomputed" => (EncoderChoice::Precomputed, 384),
            other => bail!("unknown encoder '{other}' in checkpoint identity '{identity}'"),
        };
        let args = EncoderArgs { encoder, model_dir, hash_dim, vectors, instruction_clauses: 0, text_pooling };
        args.build()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(encoder: EncoderChoice, text_pooling: PoolingChoice) -> EncoderArgs {
        EncoderArgs { encoder, model_dir: None, hash_dim: 384, vectors: None, instruction_clauses: 0, text_pooling }
    }

    #[test]
    fn pooling_is_refused_for_encoders_without_tokens() {
        let e = args(EncoderChoice::Hash, PoolingChoice::Cls).build().err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains("--text-pooling"), "{e}");
        assert!(args(EncoderChoice::Hash, PoolingChoice::Model).build().is_ok());
    }

    #[test]
    fn a_checkpoint_identity_brings_back_its_pooling() {
        if find_model_dir().is_none() {
            assert!(std::env::var("CI").map_or(true, |v| v != "true"), "the MiniLM model is required when CI=true");
            return;
        }
        for identity in ["minilm-384", "minilm-cls-384", "clauses8-minilm-cls-384"] {
            let encoder = EncoderArgs::from_identity(identity, None, None).expect("builds");
            assert_eq!(encoder.identity(), identity);
        }
        let cls = args(EncoderChoice::Minilm, PoolingChoice::Cls).build().expect("builds");
        assert_eq!(cls.identity(), "minilm-cls-384");
    }
}
