//! Transport security and bearer-token authentication for `serve`.
//!
//! - [`AuthTokens`]: the accepted bearer tokens, read from a token file (one per line,
//!   optionally `NAME TOKEN`). Token values never appear in errors, logs or `Debug`.
//! - [`AuthLayer`]: a tower layer in front of every gRPC service. Health
//!   (`/grpc.health.v1.Health/*`) passes without a token so probes keep working; every
//!   other path needs `authorization: Bearer <token>` and gets the token's [`Identity`] in
//!   its request extensions (tonic hands them on as `tonic::Request::extensions()`), or is
//!   answered UNAUTHENTICATED without reaching the service.
//! - [`TlsFiles`]: the PEM files of `--tls-cert`, `--tls-key` and `--tls-client-ca`
//!   (mTLS: client certificates signed by that CA are required).
//!
//! Contexts are bound to the [`Identity`]: another identity asking for the same context
//! id gets NOT_FOUND.

use std::collections::HashMap;
use std::fmt;
use std::future::Future;
use std::path::{Path, PathBuf};
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;

use tonic::transport::{Certificate, Server, ServerTlsConfig};

/// Who made a request, as the auth layer established it (the token's name, never the
/// token itself). Absent when auth is off.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Identity(pub Arc<str>);

/// Requests to these paths pass without a token (load balancer and orchestrator probes).
const HEALTH_PREFIX: &str = "/grpc.health.v1.Health/";

/// The UNAUTHENTICATED message when no bearer token was sent.
pub const MISSING_TOKEN: &str =
    "missing bearer token: send the metadata `authorization: Bearer <token>`";
/// The UNAUTHENTICATED message when the token is not in the token file.
pub const INVALID_TOKEN: &str = "invalid bearer token";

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

/// Checks one request: `Ok(None)` for a path that needs no token, `Ok(Some(id))` for a
/// valid token, `Err` with the UNAUTHENTICATED status otherwise.
fn check<B>(
    tokens: &AuthTokens,
    req: &http::Request<B>,
) -> Result<Option<Identity>, tonic::Status> {
    if req.uri().path().starts_with(HEALTH_PREFIX) {
        return Ok(None);
    }
    let token = req
        .headers()
        .get(http::header::AUTHORIZATION)
        .and_then(|v| bearer_token(v.as_bytes()))
        .ok_or_else(|| tonic::Status::unauthenticated(MISSING_TOKEN))?;
    match tokens.verify(token) {
        Some(identity) => Ok(Some(identity)),
        None => Err(tonic::Status::unauthenticated(INVALID_TOKEN)),
    }
}

/// The token of an `authorization` header value `Bearer <token>` (scheme case-insensitive).
fn bearer_token(value: &[u8]) -> Option<&[u8]> {
    const SCHEME: &[u8] = b"bearer ";
    if value.len() <= SCHEME.len() || !value[..SCHEME.len()].eq_ignore_ascii_case(SCHEME) {
        return None;
    }
    let token = value[SCHEME.len()..].trim_ascii();
    (!token.is_empty()).then_some(token)
}

/// Tower layer that enforces bearer-token auth (see the module docs); a layer made with
/// [`AuthLayer::optional`]`(None)` lets everything through.
#[derive(Debug, Clone)]
pub struct AuthLayer {
    tokens: Option<Arc<AuthTokens>>,
}

impl AuthLayer {
    /// Requires one of `tokens` on every non-health request.
    pub fn new(tokens: Arc<AuthTokens>) -> Self {
        AuthLayer {
            tokens: Some(tokens),
        }
    }

    /// Auth on with `Some`, a pass-through layer with `None`.
    pub fn optional(tokens: Option<Arc<AuthTokens>>) -> Self {
        AuthLayer { tokens }
    }
}

impl<S> tower::Layer<S> for AuthLayer {
    type Service = AuthService<S>;

    fn layer(&self, inner: S) -> Self::Service {
        AuthService {
            inner,
            tokens: self.tokens.clone(),
        }
    }
}

/// The service [`AuthLayer`] wraps around the server's routes.
#[derive(Debug, Clone)]
pub struct AuthService<S> {
    inner: S,
    tokens: Option<Arc<AuthTokens>>,
}

impl<S, B, ResBody> tower::Service<http::Request<B>> for AuthService<S>
where
    S: tower::Service<http::Request<B>, Response = http::Response<ResBody>>,
    ResBody: Default,
{
    type Response = http::Response<ResBody>;
    type Error = S::Error;
    type Future = AuthFuture<S::Future, ResBody>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut req: http::Request<B>) -> Self::Future {
        if let Some(tokens) = &self.tokens {
            match check(tokens, &req) {
                Ok(Some(identity)) => {
                    req.extensions_mut().insert(identity);
                }
                Ok(None) => {}
                Err(status) => {
                    tracing::debug!(path = req.uri().path(), "refused: {}", status.message());
                    return AuthFuture::Refused {
                        response: Some(status.into_http()),
                    };
                }
            }
        }
        AuthFuture::Inner {
            future: self.inner.call(req),
        }
    }
}

pin_project_lite::pin_project! {
    /// The response future of [`AuthService`]: the wrapped service's, or an immediate
    /// UNAUTHENTICATED.
    #[project = AuthFutureProj]
    pub enum AuthFuture<F, B> {
        Inner { #[pin] future: F },
        Refused { response: Option<http::Response<B>> },
    }
}

impl<F, B, E> Future for AuthFuture<F, B>
where
    F: Future<Output = Result<http::Response<B>, E>>,
{
    type Output = Result<http::Response<B>, E>;

    fn poll(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Self::Output> {
        match self.project() {
            AuthFutureProj::Inner { future } => future.poll(cx),
            AuthFutureProj::Refused { response } => Poll::Ready(Ok(response
                .take()
                .expect("AuthFuture polled after completion"))),
        }
    }
}

/// How long a client may take to finish the TLS handshake.
const TLS_HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);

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

fn read_pem(what: &'static str, path: &Path) -> Result<Vec<u8>, TlsError> {
    std::fs::read(path).map_err(|source| TlsError::Read {
        what,
        path: path.to_path_buf(),
        source,
    })
}

impl TlsFiles {
    /// Reads the files and turns TLS on for `builder`.
    pub fn apply<L>(&self, builder: Server<L>) -> Result<Server<L>, TlsError> {
        let cert = read_pem("certificate", &self.cert)?;
        let key = read_pem("private key", &self.key)?;
        let mut config = ServerTlsConfig::new()
            .identity(tonic::transport::Identity::from_pem(cert, key))
            .timeout(TLS_HANDSHAKE_TIMEOUT);
        if let Some(ca) = &self.client_ca {
            config = config.client_ca_root(Certificate::from_pem(read_pem("client CA", ca)?));
        }
        builder.tls_config(config).map_err(|e| TlsError::Invalid {
            cert: self.cert.clone(),
            key: self.key.clone(),
            client_ca: self.client_ca.clone(),
            reason: error_chain(&e),
        })
    }
}

fn error_chain(e: &dyn std::error::Error) -> String {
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
pub(crate) fn log_security(tls: Option<&TlsFiles>, auth: Option<&AuthTokens>) {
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
            "bearer-token auth on ({} tokens); health stays open",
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
    use std::convert::Infallible;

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
        let shown = format!("{t:?} {:?}", AuthLayer::new(Arc::clone(&t)));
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
    fn bearer_header_parsing() {
        assert_eq!(bearer_token(b"Bearer abc"), Some(&b"abc"[..]));
        assert_eq!(bearer_token(b"bearer  abc "), Some(&b"abc"[..]));
        assert_eq!(bearer_token(b"BEARER abc"), Some(&b"abc"[..]));
        assert_eq!(bearer_token(b"Bearer "), None);
        assert_eq!(bearer_token(b"Bearer    "), None);
        assert_eq!(bearer_token(b"Basic abc"), None);
        assert_eq!(bearer_token(b"abc"), None);
    }

    /// A routes stand-in that answers with the identity it was given.
    #[derive(Clone)]
    struct Echo;

    impl tower::Service<http::Request<()>> for Echo {
        type Response = http::Response<String>;
        type Error = Infallible;
        type Future = std::future::Ready<Result<Self::Response, Infallible>>;

        fn poll_ready(&mut self, _: &mut Context<'_>) -> Poll<Result<(), Infallible>> {
            Poll::Ready(Ok(()))
        }

        fn call(&mut self, req: http::Request<()>) -> Self::Future {
            let who = req
                .extensions()
                .get::<Identity>()
                .map_or("anonymous".to_owned(), |i| i.0.to_string());
            std::future::ready(Ok(http::Response::new(who)))
        }
    }

    fn call(layer: &AuthLayer, path: &str, auth: Option<&str>) -> http::Response<String> {
        use tower::{Layer, Service};
        let mut req = http::Request::builder().uri(path);
        if let Some(a) = auth {
            req = req.header(http::header::AUTHORIZATION, a);
        }
        let mut svc = layer.layer(Echo);
        let mut fut = std::pin::pin!(svc.call(req.body(()).unwrap()));
        let mut cx = Context::from_waker(std::task::Waker::noop());
        match fut.as_mut().poll(&mut cx) {
            Poll::Ready(r) => r.unwrap(),
            Poll::Pending => panic!("the auth layer should answer at once"),
        }
    }

    fn grpc_status(r: &http::Response<String>) -> Option<(String, String)> {
        let h = r.headers();
        Some((
            h.get("grpc-status")?.to_str().unwrap().to_owned(),
            h.get("grpc-message")?.to_str().unwrap().to_owned(),
        ))
    }

    #[test]
    fn layer_checks_tokens_sets_identity_and_lets_health_through() {
        let tokens = Arc::new(parse("robot-a tok-a\ntok-b\n").unwrap());
        let layer = AuthLayer::new(tokens);
        let act = "/vla_attc.v1.PolicyService/Act";

        let r = call(&layer, act, Some("Bearer tok-a"));
        assert_eq!(r.body(), "robot-a");
        assert!(grpc_status(&r).is_none());
        assert_eq!(call(&layer, act, Some("Bearer tok-b")).body(), "token-2");

        let unauthenticated = (tonic::Code::Unauthenticated as i32).to_string();
        for (auth, message) in [
            (None, MISSING_TOKEN),
            (Some("tok-a"), MISSING_TOKEN),
            (Some("Basic tok-a"), MISSING_TOKEN),
            (Some("Bearer tok-c"), INVALID_TOKEN),
            (Some("Bearer tok-a2"), INVALID_TOKEN),
        ] {
            let r = call(&layer, act, auth);
            let (code, msg) = grpc_status(&r).unwrap_or_else(|| panic!("{auth:?} passed"));
            assert_eq!(code, unauthenticated, "{auth:?}");
            let msg = percent_decode(&msg);
            assert_eq!(msg, message, "{auth:?}");
            assert!(r.body().is_empty());
        }

        let health = call(&layer, "/grpc.health.v1.Health/Check", None);
        assert_eq!(health.body(), "anonymous");
        let health = call(&layer, "/grpc.health.v1.Health/Watch", Some("Bearer nope"));
        assert_eq!(health.body(), "anonymous");
        // Reflection is not health: it needs a token too.
        let r = call(
            &layer,
            "/grpc.reflection.v1.ServerReflection/ServerReflectionInfo",
            None,
        );
        assert!(grpc_status(&r).is_some());

        let off = AuthLayer::optional(None);
        assert_eq!(call(&off, act, None).body(), "anonymous");
    }

    /// gRPC percent-encodes `grpc-message`.
    fn percent_decode(s: &str) -> String {
        let b = s.as_bytes();
        let mut out = Vec::new();
        let mut i = 0;
        while i < b.len() {
            if b[i] == b'%' && i + 2 < b.len() {
                out.push(u8::from_str_radix(&s[i + 1..i + 3], 16).unwrap());
                i += 3;
            } else {
                out.push(b[i]);
                i += 1;
            }
        }
        String::from_utf8(out).unwrap()
    }
}
