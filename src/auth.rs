//! Who may call, and over what: the token file ([`AuthTokens`]: `TOKEN` or `NAME TOKEN`
//! per line, `#` comments) and the TLS files ([`TlsFiles`]), shared by every front end
//! (the gRPC layer in `api::auth`, the openpi endpoint). A leaf.
//!
//! Invariants: token values never appear in errors, logs or `Debug`; a presented token is
//! compared in constant time; the identity a token stands for is its name (or a digest of
//! it), and contexts are bound to it.

use std::collections::HashMap;
use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

/// Who made a request, as the auth layer established it (the token's name, never the
/// token itself). Absent when auth is off.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Identity(pub Arc<str>);

/// Why a token file was refused. Messages name the file and line, never a token.
#[derive(Debug, thiserror::Error)]
pub enum TokenFileError {
    #[error("cannot read the token file {path}: {source}")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("the token file {path} holds no tokens (one per line, `TOKEN` or `NAME TOKEN`)")]
    Empty { path: PathBuf },
    #[error("{path}:{line}: the same token as on line {first}; every token must be distinct")]
    Duplicate {
        path: PathBuf,
        line: usize,
        first: usize,
    },
    #[error("{path}:{line}: expected `TOKEN` or `NAME TOKEN`, found {fields} fields")]
    Fields {
        path: PathBuf,
        line: usize,
        fields: usize,
    },
    #[error(
        "{path}:{line}: a token must be printable ASCII without spaces (it travels in an HTTP header)"
    )]
    Charset { path: PathBuf, line: usize },
}

/// One accepted token.
struct Entry {
    identity: Identity,
    token: Box<[u8]>,
}

/// The accepted bearer tokens with the identity each one stands for.
pub struct AuthTokens {
    entries: Vec<Entry>,
}

impl AuthTokens {
    /// Reads a token file: one token per non-empty line, lines starting with `#` are
    /// comments, a line `NAME TOKEN` names its token's identity (a bare `TOKEN` on line
    /// `n` is `token-<n>`). Empty files and repeated tokens are errors.
    pub fn load(path: &Path) -> Result<Self, TokenFileError> {
        let text = std::fs::read_to_string(path).map_err(|source| TokenFileError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(&text, path)
    }

    /// Parses the contents of a token file; `path` only names it in errors.
    pub fn parse(text: &str, path: &Path) -> Result<Self, TokenFileError> {
        let mut entries = Vec::new();
        let mut seen: HashMap<&str, usize> = HashMap::new();
        for (index, raw) in text.lines().enumerate() {
            let line = index + 1;
            let trimmed = raw.trim();
            if trimmed.is_empty() || trimmed.starts_with('#') {
                continue;
            }
            let fields: Vec<&str> = trimmed.split_whitespace().collect();
            let (name, token) = match fields.as_slice() {
                [token] => (format!("token-{line}"), *token),
                [name, token] => ((*name).to_owned(), *token),
                _ => {
                    return Err(TokenFileError::Fields {
                        path: path.to_path_buf(),
                        line,
                        fields: fields.len(),
                    })
                }
            };
            if !token.bytes().all(|b| b.is_ascii_graphic()) {
                return Err(TokenFileError::Charset {
                    path: path.to_path_buf(),
                    line,
                });
            }
            if let Some(&first) = seen.get(token) {
                return Err(TokenFileError::Duplicate {
                    path: path.to_path_buf(),
                    line,
                    first,
                });
            }
            seen.insert(token, line);
            entries.push(Entry {
                identity: Identity(name.into()),
                token: token.as_bytes().into(),
            });
        }
        if entries.is_empty() {
            return Err(TokenFileError::Empty {
                path: path.to_path_buf(),
            });
        }
        Ok(AuthTokens { entries })
    }

    /// How many tokens are accepted.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// Always false for a loaded file (an empty one is refused).
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// The identities, in file order (one per token; names may repeat, e.g. while rotating).
    pub fn identities(&self) -> impl Iterator<Item = &Identity> {
        self.entries.iter().map(|e| &e.identity)
    }

    /// The identity of `token`, if it is accepted. Every stored token is compared in
    /// full, in time that does not depend on where the bytes differ.
    pub fn verify(&self, token: &[u8]) -> Option<Identity> {
        let mut found = None;
        for entry in &self.entries {
            if constant_time_eq(&entry.token, token) {
                found = Some(&entry.identity);
            }
        }
        found.cloned()
    }
}

impl fmt::Debug for AuthTokens {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("AuthTokens")
            .field(
                "identities",
                &self.identities().map(|i| &*i.0).collect::<Vec<_>>(),
            )
            .field("tokens", &"<redacted>")
            .finish()
    }
}

/// `a == b` for a stored token `a` and a presented `b`: runs over all of `a` whatever `b`
/// holds, so the time says nothing about which byte differs.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    let mut diff = u8::from(a.len() != b.len());
    for (i, &x) in a.iter().enumerate() {
        diff |= x ^ b.get(i).copied().unwrap_or(!x);
    }
    diff == 0
}

/// The token of an `authorization` header value: `Bearer <token>` (gRPC, and openpi
/// clients that send one) or `Api-Key <token>` (what `openpi-client` sends for its
/// `api_key`); schemes are case-insensitive. `schemes` picks which are accepted.
pub fn credential<'a>(value: &'a [u8], schemes: &[Scheme]) -> Option<&'a [u8]> {
    schemes.iter().find_map(|scheme| {
        let prefix = scheme.prefix();
        if value.len() <= prefix.len() || !value[..prefix.len()].eq_ignore_ascii_case(prefix) {
            return None;
        }
        let token = value[prefix.len()..].trim_ascii();
        (!token.is_empty()).then_some(token)
    })
}

/// An `authorization` scheme.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scheme {
    Bearer,
    ApiKey,
}

impl Scheme {
    fn prefix(self) -> &'static [u8] {
        match self {
            Scheme::Bearer => b"bearer ",
            Scheme::ApiKey => b"api-key ",
        }
    }
}

/// How long a client may take to finish the TLS handshake.
pub const TLS_HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);

/// The PEM files of the server's TLS identity, and optionally of the CA that client
/// certificates must be signed by (mTLS).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TlsFiles {
    /// Server certificate chain (PEM), leaf first.
    pub cert: PathBuf,
    /// Server private key (PEM: PKCS#8, PKCS#1 or SEC1).
    pub key: PathBuf,
    /// CA certificate(s) (PEM) for client certificates; `Some` makes them required.
    pub client_ca: Option<PathBuf>,
}

/// Why TLS could not be set up. Messages name the files.
#[derive(Debug, thiserror::Error)]
pub enum TlsError {
    #[error("cannot read the TLS {what} file {path}: {source}")]
    Read {
        what: &'static str,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(
        "invalid TLS setup from certificate {cert}, key {key}{}: {reason}",
        .client_ca.as_ref().map(|p| format!(", client CA {}", p.display())).unwrap_or_default()
    )]
    Invalid {
        cert: PathBuf,
        key: PathBuf,
        client_ca: Option<PathBuf>,
        /// The whole error chain (tonic's own message is only "transport error").
        reason: String,
    },
}

/// Reads one PEM file, naming it in the error.
pub fn read_pem(what: &'static str, path: &Path) -> Result<Vec<u8>, TlsError> {
    std::fs::read(path).map_err(|source| TlsError::Read {
        what,
        path: path.to_path_buf(),
        source,
    })
}

impl TlsFiles {
    /// A TLS setup error naming these files.
    pub fn invalid(&self, reason: String) -> TlsError {
        TlsError::Invalid {
            cert: self.cert.clone(),
            key: self.key.clone(),
            client_ca: self.client_ca.clone(),
            reason,
        }
    }

    /// A rustls server configuration (for the front ends that are not tonic): the
    /// certificate chain and key, and with a client CA, required client certificates.
    pub fn server_config(&self) -> Result<rustls::ServerConfig, TlsError> {
        use rustls::pki_types::pem::PemObject;
        use rustls::pki_types::{CertificateDer, PrivateKeyDer};
        let certs = CertificateDer::pem_slice_iter(&read_pem("certificate", &self.cert)?)
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| self.invalid(format!("certificate: {e}")))?;
        let key = PrivateKeyDer::from_pem_slice(&read_pem("private key", &self.key)?)
            .map_err(|e| self.invalid(format!("private key: {e}")))?;
        // The provider tonic uses for gRPC (rustls with ring).
        #[allow(deprecated)]
        let provider = Arc::new(rustls::crypto::ring::default_provider());
        let builder = rustls::ServerConfig::builder_with_provider(Arc::clone(&provider))
            .with_safe_default_protocol_versions()
            .map_err(|e| self.invalid(error_chain(&e)))?;
        let builder = match &self.client_ca {
            None => builder.with_no_client_auth(),
            Some(ca) => {
                let mut roots = rustls::RootCertStore::empty();
                for cert in CertificateDer::pem_slice_iter(&read_pem("client CA", ca)?) {
                    let cert = cert.map_err(|e| self.invalid(format!("client CA: {e}")))?;
                    roots
                        .add(cert)
                        .map_err(|e| self.invalid(format!("client CA: {e}")))?;
                }
                let verifier = rustls::server::WebPkiClientVerifier::builder_with_provider(
                    roots.into(),
                    provider,
                )
                .build()
                .map_err(|e| self.invalid(error_chain(&e)))?;
                builder.with_client_cert_verifier(verifier)
            }
        };
        builder
            .with_single_cert(certs, key)
            .map_err(|e| self.invalid(error_chain(&e)))
    }
}

/// The error and its causes on one line (tonic's own message is only "transport error").
pub fn error_chain(e: &dyn std::error::Error) -> String {
    let mut out = e.to_string();
    let mut next = e.source();
    while let Some(s) = next {
        out.push_str(": ");
        out.push_str(&s.to_string());
        next = s.source();
    }
    out
}

/// Logs whether TLS, mTLS and auth are on (token counts, never tokens).
pub fn log_security(tls: Option<&TlsFiles>, auth: Option<&AuthTokens>) {
    match tls {
        Some(TlsFiles {
            cert,
            client_ca: Some(ca),
            ..
        }) => tracing::info!(
            "TLS on with {}; mTLS on: client certificates signed by {} are required",
            cert.display(),
            ca.display()
        ),
        Some(files) => tracing::info!("TLS on with {}; mTLS off", files.cert.display()),
        None => tracing::info!("TLS off: connections are plaintext"),
    }
    match auth {
        Some(tokens) => tracing::info!(
            tokens = tokens.len(),
            "token auth on ({} tokens); health stays open",
            tokens.len()
        ),
        None => tracing::info!("auth off: every client is served"),
    }
    if auth.is_some() && tls.is_none() {
        tracing::warn!(
            "bearer tokens travel in plaintext: use --tls-cert/--tls-key beyond a trusted network"
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<AuthTokens, TokenFileError> {
        AuthTokens::parse(text, Path::new("/etc/tokens"))
    }

    #[test]
    fn names_comments_and_bare_tokens() {
        let t = parse("# robots\n\nrobot-a  s3cret-a\n   \n  s3cret-b\n\t# tail\nops\tS3CRET\n")
            .unwrap();
        assert_eq!(t.len(), 3);
        let names: Vec<&str> = t.identities().map(|i| &*i.0).collect();
        assert_eq!(names, ["robot-a", "token-5", "ops"]);
        assert_eq!(t.verify(b"s3cret-a"), Some(Identity("robot-a".into())));
        assert_eq!(t.verify(b"s3cret-b"), Some(Identity("token-5".into())));
        assert_eq!(t.verify(b"S3CRET"), Some(Identity("ops".into())));
        assert_eq!(t.verify(b"s3cret"), None);
        assert_eq!(t.verify(b"s3cret-ab"), None);
        assert_eq!(t.verify(b""), None);
        assert_eq!(t.verify(b"robot-a"), None, "a name is not a token");
    }

    #[test]
    fn duplicates_are_refused_naming_file_and_lines() {
        let e = parse("a tok1\nb tok2\n# x\nc tok1\n").unwrap_err();
        let msg = e.to_string();
        assert!(
            matches!(
                e,
                TokenFileError::Duplicate {
                    line: 4,
                    first: 1,
                    ..
                }
            ),
            "{e:?}"
        );
        assert!(
            msg.contains("/etc/tokens:4") && msg.contains("line 1"),
            "{msg}"
        );
        assert!(!msg.contains("tok1"), "the token leaked: {msg}");
        // The same name for two tokens is fine (rotation).
        assert_eq!(parse("a tok1\na tok2\n").unwrap().len(), 2);
    }

    #[test]
    fn empty_files_and_bad_lines_are_refused() {
        for text in ["", "\n\n", "# only a comment\n  # another\n"] {
            let e = parse(text).unwrap_err();
            assert!(matches!(e, TokenFileError::Empty { .. }), "{text:?}: {e:?}");
            assert!(e.to_string().contains("/etc/tokens"), "{e}");
        }
        let e = parse("ok\nname s3cr3t extra\n").unwrap_err();
        assert!(
            matches!(
                e,
                TokenFileError::Fields {
                    line: 2,
                    fields: 3,
                    ..
                }
            ),
            "{e:?}"
        );
        assert!(!e.to_string().contains("s3cr3t"), "{e}");
        let e = parse("name tökén\n").unwrap_err();
        assert!(
            matches!(e, TokenFileError::Charset { line: 1, .. }),
            "{e:?}"
        );
        let e = AuthTokens::load(Path::new("/nonexistent/vla-attc-tokens")).unwrap_err();
        assert!(
            e.to_string().contains("/nonexistent/vla-attc-tokens"),
            "{e}"
        );
    }

    #[test]
    fn debug_redacts_tokens() {
        let t = Arc::new(parse("robot-a hunter2-secret\nxyzzy-plugh\n").unwrap());
        let shown = format!("{t:?}");
        assert!(
            shown.contains("robot-a") && shown.contains("token-2"),
            "{shown}"
        );
        assert!(shown.contains("<redacted>"), "{shown}");
        assert!(
            !shown.contains("hunter2") && !shown.contains("xyzzy"),
            "{shown}"
        );
    }

    #[test]
    fn constant_time_eq_is_eq() {
        for (a, b) in [
            (&b"abc"[..], &b"abc"[..]),
            (b"abc", b"abd"),
            (b"abc", b"ab"),
            (b"ab", b"abc"),
            (b"", b""),
            (b"a", b""),
            (b"\xff", b""),
        ] {
            assert_eq!(constant_time_eq(a, b), a == b, "{a:?} {b:?}");
        }
    }

    #[test]
    fn authorization_header_parsing() {
        let bearer = |v: &'static [u8]| credential(v, &[Scheme::Bearer]);
        assert_eq!(bearer(b"Bearer abc"), Some(&b"abc"[..]));
        assert_eq!(bearer(b"bearer  abc "), Some(&b"abc"[..]));
        assert_eq!(bearer(b"BEARER abc"), Some(&b"abc"[..]));
        assert_eq!(bearer(b"Bearer "), None);
        assert_eq!(bearer(b"Bearer    "), None);
        assert_eq!(bearer(b"Basic abc"), None);
        assert_eq!(bearer(b"abc"), None);
        assert_eq!(bearer(b"Api-Key abc"), None);
        let both = |v: &'static [u8]| credential(v, &[Scheme::Bearer, Scheme::ApiKey]);
        assert_eq!(both(b"Api-Key abc"), Some(&b"abc"[..]));
        assert_eq!(both(b"api-key abc"), Some(&b"abc"[..]));
        assert_eq!(both(b"Bearer abc"), Some(&b"abc"[..]));
        assert_eq!(both(b"Api-Key "), None);
    }
}
