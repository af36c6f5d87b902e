//! Bearer-token authentication and TLS for the gRPC server.
//!
//! - [`AuthLayer`]: a tower layer in front of every gRPC service. Health
//!   (`/grpc.health.v1.Health/*`) passes without a token so probes keep working; every
//!   other path needs `authorization: Bearer <token>` and gets the token's [`Identity`] in
//!   its request extensions (tonic hands them on as `tonic::Request::extensions()`), or is
//!   answered UNAUTHENTICATED without reaching the service.
//! - [`apply_tls`]: the files of [`TlsFiles`] into tonic's TLS config (mTLS: client
//!   certificates signed by the client CA are required).
//!
//! Contexts are bound to the [`Identity`]: another identity asking for the same context
//! id gets NOT_FOUND.

use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};

use tonic::transport::{Certificate, Server, ServerTlsConfig};

use crate::auth::{
    credential, error_chain, read_pem, AuthTokens, Identity, Scheme, TlsError, TlsFiles,
    TLS_HANDSHAKE_TIMEOUT,
};

/// Requests to these paths pass without a token (load balancer and orchestrator probes).
const HEALTH_PREFIX: &str = "/grpc.health.v1.Health/";

/// The UNAUTHENTICATED message when no bearer token was sent.
pub const MISSING_TOKEN: &str =
    "missing bearer token: send the metadata `authorization: Bearer <token>`";
/// The UNAUTHENTICATED message when the token is not in the token file.
pub const INVALID_TOKEN: &str = "invalid bearer token";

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
        .and_then(|v| credential(v.as_bytes(), &[Scheme::Bearer]))
        .ok_or_else(|| tonic::Status::unauthenticated(MISSING_TOKEN))?;
    match tokens.verify(token) {
        Some(identity) => Ok(Some(identity)),
        None => Err(tonic::Status::unauthenticated(INVALID_TOKEN)),
    }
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

/// Reads the files and turns TLS on for `builder`.
pub fn apply_tls<L>(files: &TlsFiles, builder: Server<L>) -> Result<Server<L>, TlsError> {
    let cert = read_pem("certificate", &files.cert)?;
    let key = read_pem("private key", &files.key)?;
    let mut config = ServerTlsConfig::new()
        .identity(tonic::transport::Identity::from_pem(cert, key))
        .timeout(TLS_HANDSHAKE_TIMEOUT);
    if let Some(ca) = &files.client_ca {
        config = config.client_ca_root(Certificate::from_pem(read_pem("client CA", ca)?));
    }
    builder
        .tls_config(config)
        .map_err(|e| files.invalid(error_chain(&e)))
}

#[cfg(test)]
mod tests {
    use std::convert::Infallible;

    use super::*;

    fn parse(text: &str) -> AuthTokens {
        AuthTokens::parse(text, std::path::Path::new("/etc/tokens")).unwrap()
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
        let tokens = Arc::new(parse("robot-a tok-a\ntok-b\n"));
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
