//! TLS and token settings of the command line ([`SecurityArgs`], shared with the replay
//! binary through `vlngpt-proto`), and the random token of a local-mode run.

pub use vlngpt_proto::security::SecurityArgs;

/// A fresh random token for the processes of one local-mode run.
pub fn random_token() -> String {
    use rand::RngCore;
    let mut bytes = [0u8; 24];
    rand::rng().fill_bytes(&mut bytes);
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}
