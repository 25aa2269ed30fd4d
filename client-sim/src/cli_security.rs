//! Command-line options for reaching a secured e3pose server (its `[auth]`
//! token and `[tls]` certificate), shared by `e3pose-sim` and `e3pose replay`.

use std::path::PathBuf;

use crate::link::{ClientSecurity, GrpcTarget, SecurityError};

/// The environment variable the server also reads its token from.
pub const TOKEN_ENV: &str = "E3POSE_TOKEN";

#[derive(Debug, Clone, Default, clap::Args)]
pub struct ClientSecurityArgs {
    /// File holding the server's bearer token (the server's [auth]
    /// token_file). Without it, E3POSE_TOKEN is used when set.
    #[arg(long)]
    pub token_file: Option<PathBuf>,
    /// PEM file of the CA that signed the server's certificate: connect with
    /// TLS (a bare host:port then means https://).
    #[arg(long)]
    pub tls_ca: Option<PathBuf>,
    /// Name the server's certificate must carry (default: the address's host).
    #[arg(long, requires = "tls_ca")]
    pub tls_domain: Option<String>,
}

impl ClientSecurityArgs {
    pub fn security(&self) -> Result<ClientSecurity, SecurityError> {
        let mut s = ClientSecurity::default();
        if let Some(path) = &self.token_file {
            s = s.with_token_file(path)?;
        } else if let Ok(token) = std::env::var(TOKEN_ENV) {
            s = s.with_token(&token)?;
        }
        if let Some(ca) = &self.tls_ca {
            s = s.with_tls_ca_file(ca, self.tls_domain.clone())?;
        }
        Ok(s)
    }

    pub fn target(&self, addr: &str) -> Result<GrpcTarget, SecurityError> {
        Ok(GrpcTarget::new(addr, self.security()?))
    }
}
