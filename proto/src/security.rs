//! Transport security shared by every server and client: optional TLS (rustls, PEM files
//! from the command line or a mounted Secret) and an optional shared bearer token that a
//! server checks on every call before any handler runs. Rejected calls get
//! `Unauthenticated` and are counted in `rpc_rejected_total{reason}` (under the process's
//! metric prefix, e.g. `vlngpt_replay_rpc_rejected_total`).
//!
//! A server with a certificate serves only TLS; a client with a CA certificate connects
//! only over TLS and trusts only that CA (there is no system root store: cluster
//! certificates come from the cluster's own CA).

use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use prometheus::{IntCounterVec, Opts, Registry};
use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::Interceptor;
use tonic::transport::{Certificate, ClientTlsConfig, Identity, ServerTlsConfig};
use tonic::{Request, Status};

/// The metadata key of the bearer token.
pub const AUTHORIZATION: &str = "authorization";

/// Where the TLS material and the token come from (paths are read when the process starts).
#[derive(Clone, Default)]
pub struct SecuritySettings {
    /// Server certificate chain (PEM); with `tls_key`, servers speak only TLS.
    pub tls_cert: Option<PathBuf>,
    /// Server private key (PEM).
    pub tls_key: Option<PathBuf>,
    /// CA certificate (PEM) that clients trust; with it, clients connect only over TLS.
    pub tls_ca: Option<PathBuf>,
    /// Name the client expects in the server's certificate, when it is not the host name
    /// of the endpoint (for example one certificate for every replay shard).
    pub tls_domain: Option<String>,
    /// The shared token; servers require it and clients send it.
    pub token: Option<String>,
}

impl fmt::Debug for SecuritySettings {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("SecuritySettings")
            .field("tls_cert", &self.tls_cert)
            .field("tls_key", &self.tls_key)
            .field("tls_ca", &self.tls_ca)
            .field("tls_domain", &self.tls_domain)
            .field("token", &self.token.as_ref().map(|_| "<redacted>"))
            .finish()
    }
}

/// A security setting that cannot be used; names the file or field.
#[derive(Debug, thiserror::Error)]
pub enum SecurityError {
    /// A PEM file could not be read.
    #[error("reading {what} '{path}': {source}")]
    Read {
        /// Which setting.
        what: &'static str,
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// An inconsistent or malformed setting.
    #[error("{0}")]
    Invalid(String),
}

fn read_pem(what: &'static str, path: &Path) -> Result<Vec<u8>, SecurityError> {
    std::fs::read(path).map_err(|source| SecurityError::Read { what, path: path.to_path_buf(), source })
}

fn check_token(token: &str) -> Result<(), SecurityError> {
    if token.is_empty() {
        return Err(SecurityError::Invalid("the auth token is empty".into()));
    }
    if !token.bytes().all(|b| b.is_ascii_graphic()) {
        return Err(SecurityError::Invalid("the auth token must be printable ASCII without spaces".into()));
    }
    Ok(())
}

impl SecuritySettings {
    /// Whether clients use TLS.
    pub fn client_tls(&self) -> bool {
        self.tls_ca.is_some()
    }

    /// Loads the server side: TLS identity (when both files are set) and the token check,
    /// whose rejections are counted in `registry`.
    pub fn server(&self, registry: &Registry) -> Result<ServerSecurity, SecurityError> {
        let tls = match (&self.tls_cert, &self.tls_key) {
            (Some(cert), Some(key)) => {
                let identity = Identity::from_pem(read_pem("TLS certificate", cert)?, read_pem("TLS key", key)?);
                Some(ServerTlsConfig::new().identity(identity))
            }
            (None, None) => None,
            _ => {
                return Err(SecurityError::Invalid(
                    "a TLS certificate needs its key and the key its certificate".into(),
                ))
            }
        };
        if let Some(t) = &self.token {
            check_token(t)?;
        }
        let rejected = IntCounterVec::new(
            Opts::new("rpc_rejected_total", "gRPC calls rejected before any handler ran"),
            &["reason"],
        )
        .map_err(|e| SecurityError::Invalid(format!("metrics: {e}")))?;
        // a registry shared by two servers in one process already has it: count there
        let rejected = match registry.register(Box::new(rejected.clone())) {
            Ok(()) => rejected,
            Err(prometheus::Error::AlreadyReg) => rejected,
            Err(e) => return Err(SecurityError::Invalid(format!("metrics: {e}"))),
        };
        let auth = ServerAuth { token: self.token.as_deref().map(|t| Arc::from(t.as_bytes())), rejected };
        Ok(ServerSecurity { tls, auth })
    }

    /// Loads the client side: TLS trust (when a CA is set) and the token to send.
    pub fn client(&self) -> Result<ClientSecurity, SecurityError> {
        let tls = match &self.tls_ca {
            Some(ca) => {
                let mut config = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(read_pem("TLS CA", ca)?));
                if let Some(domain) = &self.tls_domain {
                    config = config.domain_name(domain.clone());
                }
                Some(config)
            }
            None => None,
        };
        let token = match &self.token {
            Some(t) => {
                check_token(t)?;
                let value: MetadataValue<Ascii> = format!("Bearer {t}")
                    .parse()
                    .map_err(|_| SecurityError::Invalid("the auth token is not a valid header value".into()))?;
                Some(value)
            }
            None => None,
        };
        Ok(ClientSecurity { tls, token: BearerToken(token), fixed_domain: self.tls_domain.is_some() })
    }
}

/// The server half: TLS configuration and the token check.
#[derive(Debug, Clone)]
pub struct ServerSecurity {
    /// TLS, when configured.
    pub tls: Option<ServerTlsConfig>,
    /// The interceptor every service is wrapped in.
    pub auth: ServerAuth,
}

/// Checks the bearer token of every call; counts what it rejects.
#[derive(Clone)]
pub struct ServerAuth {
    token: Option<Arc<[u8]>>,
    rejected: IntCounterVec,
}

impl fmt::Debug for ServerAuth {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("ServerAuth").field("token_required", &self.token.is_some()).finish()
    }
}

/// Compares without an early exit, so timing does not reveal how much of a guess matched.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

impl Interceptor for ServerAuth {
    fn call(&mut self, request: Request<()>) -> Result<Request<()>, Status> {
        let Some(expected) = &self.token else { return Ok(request) };
        let reject = |reason: &str, message: &str| {
            self.rejected.with_label_values(&[reason]).inc();
            Err(Status::unauthenticated(message.to_string()))
        };
        let Some(header) = request.metadata().get(AUTHORIZATION) else {
            return reject("missing_token", "this server requires a bearer token");
        };
        let presented = header.as_bytes().strip_prefix(b"Bearer ").unwrap_or(b"");
        if constant_time_eq(presented, expected) {
            Ok(request)
        } else {
            reject("wrong_token", "the bearer token is not accepted")
        }
    }
}

/// The client half: TLS configuration and the token interceptor.
#[derive(Debug, Clone, Default)]
pub struct ClientSecurity {
    /// TLS, when configured.
    pub tls: Option<ClientTlsConfig>,
    /// Adds the token to every call.
    pub token: BearerToken,
    /// Whether the expected certificate name is set explicitly (otherwise it is the host
    /// name of the endpoint as written, before any address mapping).
    pub fixed_domain: bool,
}

/// Adds `authorization: Bearer <token>` to every call (nothing when there is no token).
#[derive(Clone, Default)]
pub struct BearerToken(Option<MetadataValue<Ascii>>);

impl fmt::Debug for BearerToken {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(if self.0.is_some() { "BearerToken(<redacted>)" } else { "BearerToken(none)" })
    }
}

impl Interceptor for BearerToken {
    fn call(&mut self, mut request: Request<()>) -> Result<Request<()>, Status> {
        if let Some(v) = &self.0 {
            request.metadata_mut().insert(AUTHORIZATION, v.clone());
        }
        Ok(request)
    }
}

/// A channel whose calls carry the token.
pub type AuthChannel = tonic::service::interceptor::InterceptedService<tonic::transport::Channel, BearerToken>;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn token_check_counts_and_rejects() {
        let registry = Registry::new();
        let settings = SecuritySettings { token: Some("s3cret".into()), ..Default::default() };
        let mut auth = settings.server(&registry).expect("server").auth;
        assert_eq!(auth.call(Request::new(())).expect_err("no token").code(), tonic::Code::Unauthenticated);
        let mut wrong = Request::new(());
        wrong.metadata_mut().insert(AUTHORIZATION, "Bearer s3cre7".parse().expect("header"));
        assert_eq!(auth.call(wrong).expect_err("wrong token").code(), tonic::Code::Unauthenticated);
        let mut client = settings.client().expect("client").token;
        let signed = client.call(Request::new(())).expect("sign");
        assert!(auth.call(signed).is_ok());
        let text = prometheus::TextEncoder::new().encode_to_string(&registry.gather()).expect("encode");
        assert!(text.contains("rpc_rejected_total{reason=\"missing_token\"} 1"), "{text}");
        assert!(text.contains("rpc_rejected_total{reason=\"wrong_token\"} 1"), "{text}");
    }

    #[test]
    fn bad_settings_name_what_is_wrong() {
        let r = Registry::new();
        let half = SecuritySettings { tls_cert: Some("/nonexistent/cert.pem".into()), ..Default::default() };
        assert!(half.server(&r).expect_err("half").to_string().contains("needs its key"));
        let missing = SecuritySettings { tls_ca: Some("/nonexistent/ca.pem".into()), ..Default::default() };
        assert!(missing.client().expect_err("missing").to_string().contains("/nonexistent/ca.pem"));
        let spaced = SecuritySettings { token: Some("a b".into()), ..Default::default() };
        assert!(spaced.client().is_err());
        assert!(!constant_time_eq(b"abc", b"abd"));
        assert!(constant_time_eq(b"abc", b"abc"));
    }
}

/// Command-line and environment settings for TLS and the shared bearer token, shared by
/// every process that serves or calls gRPC. In a cluster they come from a mounted Secret
/// (`VLNGPT_TLS_*` paths, `VLNGPT_AUTH_TOKEN` from a secret key).
#[cfg(feature = "clap")]
mod args {
    use super::SecuritySettings;

    /// TLS and token settings.
    #[derive(Debug, Clone, Default, clap::Args)]
    pub struct SecurityArgs {
        /// Server certificate chain (PEM); with --tls-key this process serves gRPC over TLS only.
        #[arg(long, env = "VLNGPT_TLS_CERT")]
        pub tls_cert: Option<std::path::PathBuf>,
        /// Server private key (PEM).
        #[arg(long, env = "VLNGPT_TLS_KEY")]
        pub tls_key: Option<std::path::PathBuf>,
        /// CA certificate (PEM) to trust; with it this process calls its peers over TLS only.
        #[arg(long, env = "VLNGPT_TLS_CA")]
        pub tls_ca: Option<std::path::PathBuf>,
        /// Name expected in peers' certificates when it differs from the endpoint's host.
        #[arg(long, env = "VLNGPT_TLS_DOMAIN")]
        pub tls_domain: Option<String>,
        /// File holding the shared bearer token (surrounding whitespace is ignored); it wins
        /// over --auth-token.
        #[arg(long, env = "VLNGPT_AUTH_TOKEN_FILE")]
        pub auth_token_file: Option<std::path::PathBuf>,
        /// The shared bearer token (prefer the environment variable: arguments show in `ps`).
        #[arg(long, env = "VLNGPT_AUTH_TOKEN", hide_env_values = true)]
        pub auth_token: Option<String>,
    }

    impl SecurityArgs {
        /// The settings, with the token file read (the error names the file).
        pub fn settings(&self) -> Result<SecuritySettings, String> {
            let token = match (&self.auth_token_file, &self.auth_token) {
                (Some(path), _) => Some(
                    std::fs::read_to_string(path)
                        .map_err(|e| format!("reading the auth token file {}: {e}", path.display()))?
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
}

#[cfg(feature = "clap")]
pub use args::SecurityArgs;
