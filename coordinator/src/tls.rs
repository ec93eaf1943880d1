//! TLS for the coordinator's user-facing listeners (DESIGN.md §2, security): the gRPC API
//! through tonic's rustls, the dashboard through axum-server's rustls acceptor. One certificate
//! and key, PEM files, checked when the coordinator starts so that a bad file is named before
//! anything listens.

use std::io;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use axum_server::tls_rustls::{RustlsAcceptor, RustlsConfig};
use tokio::net::TcpListener;
use tokio_rustls::rustls::pki_types::pem::PemObject;
use tokio_rustls::rustls::pki_types::{CertificateDer, PrivateKeyDer};
use tokio_rustls::rustls::{self, ServerConfig};

use crate::error::{Error, Result};

/// How long a client may take over its TLS handshake before it is dropped.
const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);

/// The coordinator's certificate chain and private key.
#[derive(Clone)]
pub struct ServerTls {
    cert_pem: Vec<u8>,
    key_pem: Vec<u8>,
    config: Arc<ServerConfig>,
}

impl ServerTls {
    /// Reads and checks `cert` (PEM chain, leaf first) and `key` (PEM private key).
    pub fn load(cert: &Path, key: &Path) -> Result<Self> {
        let read = |p: &Path| {
            std::fs::read(p).map_err(|e| Error::Serve(format!("cannot read {}: {e}", p.display())))
        };
        let bad = |p: &PathBuf, what: &str, e: String| {
            Error::Serve(format!("{} is not a PEM {what}: {e}", p.display()))
        };
        let (cert_path, key_path) = (cert.to_path_buf(), key.to_path_buf());
        let cert_pem = read(cert)?;
        let key_pem = read(key)?;
        let chain = CertificateDer::pem_slice_iter(&cert_pem)
            .collect::<std::result::Result<Vec<_>, _>>()
            .map_err(|e| bad(&cert_path, "certificate", e.to_string()))?;
        if chain.is_empty() {
            return Err(bad(&cert_path, "certificate", "no CERTIFICATE block".into()));
        }
        let private = PrivateKeyDer::from_pem_slice(&key_pem)
            .map_err(|e| bad(&key_path, "private key", e.to_string()))?;
        // ring, as tonic's `tls-ring` uses (aws-lc-rs would add a CMake build of a C library);
        // rustls deprecates it for lacking post-quantum key exchange.
        #[allow(deprecated)]
        let provider = Arc::new(rustls::crypto::ring::default_provider());
        let mut config = ServerConfig::builder_with_provider(provider)
            .with_safe_default_protocol_versions()
            .and_then(|b| b.with_no_client_auth().with_single_cert(chain, private))
            .map_err(|e| {
                Error::Serve(format!(
                    "{} and {} do not make a TLS identity: {e}",
                    cert_path.display(),
                    key_path.display()
                ))
            })?;
        config.alpn_protocols = vec![b"http/1.1".to_vec()];
        Ok(Self { cert_pem, key_pem, config: Arc::new(config) })
    }

    /// The gRPC server's TLS settings.
    pub fn grpc(&self) -> tonic::transport::ServerTlsConfig {
        tonic::transport::ServerTlsConfig::new()
            .identity(tonic::transport::Identity::from_pem(&self.cert_pem, &self.key_pem))
    }

    /// Serves `app` over HTTPS on `listener` through axum-server's rustls acceptor: each handshake
    /// runs in its connection's task (a slow client holds up no one) and is dropped after
    /// [`HANDSHAKE_TIMEOUT`]; a failed accept or handshake is logged and serving goes on.
    pub async fn serve(&self, listener: TcpListener, app: axum::Router) -> io::Result<()> {
        let config = RustlsConfig::from_config(self.config.clone());
        axum_server::Server::<SocketAddr>::from_listener(listener)
            .acceptor(RustlsAcceptor::new(config).handshake_timeout(HANDSHAKE_TIMEOUT))
            .accept_error_handler(|peer: Option<&SocketAddr>, e: &io::Error| match peer {
                Some(peer) => tracing::warn!("HTTPS connection from {peer}: {e}"),
                None => tracing::warn!("HTTPS accept: {e}"),
            })
            .serve(app.into_make_service())
            .await
    }
}
