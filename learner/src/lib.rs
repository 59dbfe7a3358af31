//! `vlngpt-learner`: offline Sequence-Action-Prediction pre-training and online
//! entropy-regularised (ODT) fine-tuning of the GPT-2 policy, with versioned weight
//! publication.
//!
//! Placeholder: implemented by the policy and runtime work that follows the foundation.
