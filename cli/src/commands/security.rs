//! Command-line and environment settings for TLS and the shared bearer token, shared by
//! every process that serves or calls gRPC. In a cluster they come from a mounted Secret
//! (`VLNGPT_TLS_*` paths, `VLNGPT_AUTH_TOKEN` from a secret key).

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use vlngpt_proto::security::SecuritySettings;

/// TLS and token settings.
#[derive(Debug, Clone, Default, Args)]
pub struct SecurityArgs {
    /// Server certificate chain (PEM); with --tls-key this process serves gRPC over TLS only.
    #[arg(long, env = "VLNGPT_TLS_CERT")]
    pub tls_cert: Option<PathBuf>,
    /// Server private key (PEM).
    #[arg(long, env = "VLNGPT_TLS_KEY")]
    pub tls_key: Option<PathBuf>,
    /// CA certificate (PEM) to trust; with it this process calls its peers over TLS only.
    #[arg(long, env = "VLNGPT_TLS_CA")]
    pub tls_ca: Option<PathBuf>,
    /// Name expected in peers' certificates when it differs from the endpoint's host.
    #[arg(long, env = "VLNGPT_TLS_DOMAIN")]
    pub tls_domain: Option<String>,
    /// File holding the shared bearer token (surrounding whitespace is ignored); it wins
    /// over --auth-token.
    #[arg(long, env = "VLNGPT_AUTH_TOKEN_FILE")]
    pub auth_token_file: Option<PathBuf>,
    /// The shared bearer token (prefer the environment variable: arguments show in `ps`).
    #[arg(long, env = "VLNGPT_AUTH_TOKEN", hide_env_values = true)]
    pub auth_token: Option<String>,
}

impl SecurityArgs {
    /// The settings, with the token file read.
    pub fn settings(&self) -> anyhow::Result<SecuritySettings> {
        let token = match (&self.auth_token_file, &self.auth_token) {
            (Some(path), _) => Some(
                std::fs::read_to_string(path)
                    .with_context(|| format!("reading the auth token file {}", path.display()))?
                    .trim()
                    .to_string(),
            ),
            (None, Some(t)) => Some(t.trim().to_string()),
            (None, None) => None,
        };
        Ok(SecuritySettings {
            tls_cert: self.tls_cert.clone(),
            tls_key: self.tls_key.clone(),
            tls_ca: self.tls_ca.clone(),
            tls_domain: self.tls_domain.clone(),
            token,
        })
    }
}

/// A fresh random token for the processes of one local-mode run.
pub fn random_token() -> String {
    use rand::RngCore;
    let mut bytes = [0u8; 24];
    rand::rng().fill_bytes(&mut bytes);
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}
