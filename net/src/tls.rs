//! TLS for sessions off loopback (rustls, through tokio-rustls, with the ring provider). A
//! server holds a certificate chain and key from PEM files; a client trusts a CA file, or the
//! system's roots. Both sides then read and write through the same boxed halves as plain TCP.

use rustls::pki_types::pem::PemObject;
use rustls::pki_types::{CertificateDer, PrivateKeyDer, ServerName};
use std::path::Path;
use std::sync::Arc;
use tokio::io::{AsyncRead, AsyncWrite};
use tokio::net::TcpStream;

pub type Reader = Box<dyn AsyncRead + Unpin + Send>;
pub type Writer = Box<dyn AsyncWrite + Unpin + Send>;

#[derive(Debug, thiserror::Error)]
pub enum TlsError {
    #[error("{path}: {msg}")]
    Pem { path: String, msg: String },
    #[error("{path}: no certificate in it")]
    NoCertificate { path: String },
    #[error("TLS configuration: {0}")]
    Config(#[from] rustls::Error),
    #[error("the system's root certificates: {0}")]
    Roots(String),
}

/// ring, not aws-lc-rs: it builds with nothing but a C compiler. rustls deprecates its provider
/// for lacking post-quantum key exchange; classical ECDHE is what ring offers.
#[allow(deprecated)]
fn provider() -> Arc<rustls::crypto::CryptoProvider> {
    Arc::new(rustls::crypto::ring::default_provider())
}

fn certs(path: &Path) -> Result<Vec<CertificateDer<'static>>, TlsError> {
    let p = path.display().to_string();
    let certs = CertificateDer::pem_file_iter(path)
        .and_then(|i| i.collect::<Result<Vec<_>, _>>())
        .map_err(|e| TlsError::Pem { path: p.clone(), msg: e.to_string() })?;
    if certs.is_empty() {
        return Err(TlsError::NoCertificate { path: p });
    }
    Ok(certs)
}

/// A server's certificate chain and key.
#[derive(Clone)]
pub struct TlsServer(Arc<rustls::ServerConfig>);

impl TlsServer {
    pub fn from_pem(cert: &Path, key: &Path) -> Result<Self, TlsError> {
        let chain = certs(cert)?;
        let key = PrivateKeyDer::from_pem_file(key)
            .map_err(|e| TlsError::Pem { path: key.display().to_string(), msg: e.to_string() })?;
        Self::from_der(chain, key)
    }

    pub fn from_der(chain: Vec<CertificateDer<'static>>, key: PrivateKeyDer<'static>) -> Result<Self, TlsError> {
        let cfg = rustls::ServerConfig::builder_with_provider(provider())
            .with_safe_default_protocol_versions()?
            .with_no_client_auth()
            .with_single_cert(chain, key)?;
        Ok(Self(Arc::new(cfg)))
    }

    pub async fn accept(&self, sock: TcpStream) -> std::io::Result<(Reader, Writer)> {
        let s = tokio_rustls::TlsAcceptor::from(self.0.clone()).accept(sock).await?;
        let (r, w) = tokio::io::split(s);
        Ok((Box::new(r), Box::new(w)))
    }
}

impl std::fmt::Debug for TlsServer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("TlsServer")
    }
}

/// What a client trusts.
#[derive(Clone)]
pub struct TlsClient(Arc<rustls::ClientConfig>);

impl TlsClient {
    /// Trusts the CA certificates in `ca` (PEM) only.
    pub fn with_ca(ca: &Path) -> Result<Self, TlsError> {
        Self::with_roots(certs(ca)?)
    }

    /// Trusts the system's roots.
    pub fn system() -> Result<Self, TlsError> {
        let found = rustls_native_certs::load_native_certs();
        if found.certs.is_empty() {
            return Err(TlsError::Roots(format!("none found ({} errors)", found.errors.len())));
        }
        Self::with_roots(found.certs)
    }

    pub fn with_roots(roots: Vec<CertificateDer<'static>>) -> Result<Self, TlsError> {
        let mut store = rustls::RootCertStore::empty();
        for c in roots {
            store.add(c)?;
        }
        let cfg = rustls::ClientConfig::builder_with_provider(provider())
            .with_safe_default_protocol_versions()?
            .with_root_certificates(store)
            .with_no_client_auth();
        Ok(Self(Arc::new(cfg)))
    }

    /// Verifies the server as `host` (a DNS name or an IP address, as its certificate names it).
    pub async fn connect(&self, sock: TcpStream, host: &str) -> std::io::Result<(Reader, Writer)> {
        let name = ServerName::try_from(host.to_string())
            .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidInput, format!("server name {host}: {e}")))?;
        let s = tokio_rustls::TlsConnector::from(self.0.clone()).connect(name, sock).await?;
        let (r, w) = tokio::io::split(s);
        Ok((Box::new(r), Box::new(w)))
    }
}

impl std::fmt::Debug for TlsClient {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("TlsClient")
    }
}

/// Plain TCP as the same halves.
pub fn plain(sock: TcpStream) -> (Reader, Writer) {
    let (r, w) = sock.into_split();
    (Box::new(r), Box::new(w))
}
