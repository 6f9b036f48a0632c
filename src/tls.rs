//! TLS for the gRPC listener (rustls with the ring provider, through tonic's `tls-ring`), from
//! PEM files. The HTTP listener (health, readiness, metrics, views) stays plain on its own port:
//! bind it to a private interface, or put it behind the same proxy as other scrape targets.

use std::path::{Path, PathBuf};

use tonic::transport::{Identity, ServerTlsConfig};

use crate::auth::Secret;

/// Why a TLS file could not be used. Names the file, never shows a key.
#[derive(Debug, thiserror::Error)]
pub enum TlsFileError {
    /// The file could not be read.
    #[error("cannot read TLS {what} {}: {cause}", path.display())]
    Read {
        /// "certificate" or "key".
        what: &'static str,
        /// The file.
        path: PathBuf,
        /// Why (in the message, so not a `source`: the chain would print it twice).
        cause: std::io::Error,
    },
    /// The file holds no PEM block.
    #[error("TLS {what} {} is not PEM", path.display())]
    NotPem {
        /// "certificate" or "key".
        what: &'static str,
        /// The file.
        path: PathBuf,
    },
}

/// A certificate chain and its private key, PEM.
#[derive(Debug, Clone, PartialEq)]
pub struct TlsIdentity {
    /// The certificate chain, PEM (leaf first).
    pub cert_pem: String,
    /// The private key, PEM (PKCS#8, PKCS#1 or SEC1).
    pub key_pem: Secret,
    /// Where they came from, for error messages.
    pub source: Option<(PathBuf, PathBuf)>,
}

impl TlsIdentity {
    /// Reads `cert` and `key`. Errors name the file (never the key's content).
    pub fn from_files(cert: &Path, key: &Path) -> Result<Self, TlsFileError> {
        let read = |p: &Path, what: &'static str| {
            let s = std::fs::read_to_string(p).map_err(|cause| TlsFileError::Read {
                what,
                path: p.to_path_buf(),
                cause,
            })?;
            if !s.contains("-----BEGIN ") {
                return Err(TlsFileError::NotPem {
                    what,
                    path: p.to_path_buf(),
                });
            }
            Ok(s)
        };
        Ok(Self {
            cert_pem: read(cert, "certificate")?,
            key_pem: Secret::new(read(key, "key")?),
            source: Some((cert.to_path_buf(), key.to_path_buf())),
        })
    }

    /// From PEM text (tests).
    pub fn from_pem(cert_pem: impl Into<String>, key_pem: impl Into<String>) -> Self {
        Self {
            cert_pem: cert_pem.into(),
            key_pem: Secret::new(key_pem.into()),
            source: None,
        }
    }

    /// tonic's server TLS config.
    pub fn server_config(&self) -> ServerTlsConfig {
        ServerTlsConfig::new().identity(Identity::from_pem(&self.cert_pem, self.key_pem.expose()))
    }

    /// The files, for error messages.
    pub fn describe(&self) -> String {
        match &self.source {
            Some((c, k)) => format!("{} / {}", c.display(), k.display()),
            None => "in-memory PEM".into(),
        }
    }
}
