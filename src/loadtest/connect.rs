//! How the load tester reaches a server: the URL, TLS (server CA, optional client
//! certificate for mTLS) and the bearer token, as `serve` takes them.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context as _;
use tonic::metadata::{AsciiMetadataValue, MetadataValue};
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint, Identity};

use crate::proto::policy_service_client::PolicyServiceClient;

/// TLS settings of a client.
#[derive(Debug, Clone, Default)]
pub struct ClientTls {
    /// PEM CA certificate(s) the server's certificate must chain to.
    pub ca: Option<PathBuf>,
    /// PEM client certificate and key, for a server with `--tls-client-ca`.
    pub cert: Option<PathBuf>,
    pub key: Option<PathBuf>,
    /// The name to check the server's certificate against (default: the URL's host).
    pub domain: Option<String>,
}

/// A server to connect to.
#[derive(Clone)]
pub struct Target {
    url: String,
    endpoint: Endpoint,
    token: Option<AsciiMetadataValue>,
}

impl std::fmt::Debug for Target {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // The token is a secret.
        f.debug_struct("Target")
            .field("url", &self.url)
            .field("token", &self.token.as_ref().map(|_| "<set>"))
            .finish()
    }
}

impl Target {
    /// `url` is `http://HOST:PORT`, `https://HOST:PORT` or `HOST:PORT` (plaintext). TLS is
    /// used for `https` or whenever a TLS file is given; it needs the server's CA.
    pub fn new(
        url: &str,
        tls: &ClientTls,
        token: Option<String>,
        connect_timeout: Duration,
    ) -> anyhow::Result<Target> {
        let use_tls = url.starts_with("https://")
            || tls.ca.is_some()
            || tls.cert.is_some()
            || tls.domain.is_some();
        let url = match url.split_once("://") {
            Some(("http", rest)) if use_tls => format!("https://{rest}"),
            Some(("http" | "https", _)) => url.to_string(),
            Some((scheme, _)) => {
                anyhow::bail!("--target {url}: the scheme must be http or https, not {scheme}")
            }
            None if use_tls => format!("https://{url}"),
            None => format!("http://{url}"),
        };
        let mut endpoint = Endpoint::from_shared(url.clone())
            .with_context(|| format!("--target {url} is not a valid URL"))?
            .connect_timeout(connect_timeout)
            .tcp_nodelay(true)
            .http2_keep_alive_interval(Duration::from_secs(10))
            .keep_alive_timeout(Duration::from_secs(5));
        if use_tls {
            let ca = tls.ca.as_ref().with_context(|| {
                format!("--target {url} uses TLS: --tls-ca FILE (the server's CA certificate) is required")
            })?;
            let pem = std::fs::read(ca)
                .with_context(|| format!("cannot read --tls-ca {}", ca.display()))?;
            let mut config = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(pem));
            match (&tls.cert, &tls.key) {
                (Some(cert), Some(key)) => {
                    let cert = std::fs::read(cert)
                        .with_context(|| format!("cannot read --tls-cert {}", cert.display()))?;
                    let key = std::fs::read(key)
                        .with_context(|| format!("cannot read --tls-key {}", key.display()))?;
                    config = config.identity(Identity::from_pem(cert, key));
                }
                (None, None) => {}
                _ => anyhow::bail!("--tls-cert and --tls-key go together"),
            }
            if let Some(domain) = &tls.domain {
                config = config.domain_name(domain.clone());
            }
            endpoint = endpoint
                .tls_config(config)
                .context("invalid client TLS settings")?;
        }
        let token = match token {
            Some(t) => {
                let t = t.trim();
                anyhow::ensure!(!t.is_empty(), "the token is empty");
                Some(
                    MetadataValue::try_from(format!("Bearer {t}"))
                        .map_err(|_| anyhow::anyhow!("the token must be printable ASCII"))?,
                )
            }
            None => None,
        };
        Ok(Target {
            url,
            endpoint,
            token,
        })
    }

    pub fn url(&self) -> &str {
        &self.url
    }

    /// A new connection (its own HTTP/2 connection, as a separate robot would have).
    pub async fn connect(&self) -> Result<PolicyServiceClient<Channel>, tonic::Status> {
        let channel = self.endpoint.connect().await.map_err(|e| {
            let mut msg = e.to_string();
            let mut source = std::error::Error::source(&e);
            while let Some(s) = source {
                msg = format!("{msg}: {s}");
                source = s.source();
            }
            tonic::Status::unavailable(format!("cannot connect to {}: {msg}", self.url))
        })?;
        Ok(PolicyServiceClient::new(channel))
    }

    /// `msg` as a request, with the bearer token when one is set.
    pub fn request<T>(&self, msg: T) -> tonic::Request<T> {
        let mut req = tonic::Request::new(msg);
        if let Some(t) = &self.token {
            req.metadata_mut().insert("authorization", t.clone());
        }
        req
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn target(url: &str, tls: &ClientTls) -> anyhow::Result<Target> {
        Target::new(url, tls, None, Duration::from_secs(1))
    }

    #[test]
    fn urls_get_a_scheme_and_tls_needs_a_ca() {
        let plain = ClientTls::default();
        assert_eq!(
            target("127.0.0.1:1", &plain).unwrap().url(),
            "http://127.0.0.1:1"
        );
        assert_eq!(target("http://h:2", &plain).unwrap().url(), "http://h:2");
        let e = target("https://h:3", &plain).unwrap_err();
        assert!(format!("{e:#}").contains("--tls-ca"), "{e:#}");
        let e = target("ftp://h:3", &plain).unwrap_err();
        assert!(format!("{e:#}").contains("http or https"), "{e:#}");
        let e = target(
            "h:3",
            &ClientTls {
                ca: Some("/no/such/ca.pem".into()),
                ..ClientTls::default()
            },
        )
        .unwrap_err();
        assert!(format!("{e:#}").contains("/no/such/ca.pem"), "{e:#}");
    }

    #[test]
    fn the_token_goes_in_the_authorization_header_and_not_in_debug() {
        let t = Target::new(
            "h:1",
            &ClientTls::default(),
            Some("s3cret\n".into()),
            Duration::from_secs(1),
        )
        .unwrap();
        let req = t.request(());
        assert_eq!(
            req.metadata().get("authorization").unwrap(),
            "Bearer s3cret"
        );
        assert!(!format!("{t:?}").contains("s3cret"));
    }
}
