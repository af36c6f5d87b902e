//! TLS, mTLS and token auth end to end, on every front end: in-process servers on
//! `127.0.0.1:0` with certificates made here (rcgen: a CA, a server certificate for
//! localhost/127.0.0.1 and a client certificate it signs), reached with real tonic clients
//! (gRPC) and real websocket clients (the openpi endpoint).

use std::future::Future;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use rcgen::{
    BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair,
    KeyUsagePurpose,
};
use tokio::net::TcpListener;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint, Identity};
use tonic::Code;

use vla_attc::api::auth::{INVALID_TOKEN, MISSING_TOKEN};
use vla_attc::auth::{AuthTokens, TlsFiles};
use vla_attc::cli::serve::{self as server, ServerConfig, ServerHandle};
use vla_attc::model::make_tiny::{write_checkpoint, MakeTinyOptions, Preset};
use vla_attc::model::{LoadOptions, Policy, PolicyKind};
use vla_attc::proto as pb;
use vla_attc::proto::policy_service_client::PolicyServiceClient;

mod common;
use common::serve::{observation, wait_serving_on as wait_serving};

const TOKEN_A: &str = "alpha-token-0123456789";
const TOKEN_B: &str = "beta-token-9876543210";
const TOKENS: &str =
    "# tokens of the auth test\nrobot-a alpha-token-0123456789\n\nbeta-token-9876543210\n";

/// How long any single client step may take before the test calls it a hang.
const STEP: Duration = Duration::from_secs(20);

/// PEM files of a test PKI, in a temporary directory.
struct Pki {
    dir: tempfile::TempDir,
    ca: String,
    client_cert: String,
    client_key: String,
    /// A client certificate signed by a CA the server does not trust.
    rogue_cert: String,
    rogue_key: String,
}

fn ca(name: &str) -> (String, Issuer<'static, KeyPair>) {
    let mut params = CertificateParams::new(Vec::<String>::new()).expect("ca params");
    params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    params.distinguished_name.push(DnType::CommonName, name);
    params.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
    let key = KeyPair::generate().expect("ca key");
    let cert = params.self_signed(&key).expect("ca cert");
    (cert.pem(), Issuer::new(params, key))
}

fn leaf(
    issuer: &Issuer<'static, KeyPair>,
    names: &[&str],
    usage: ExtendedKeyUsagePurpose,
) -> (String, String) {
    let mut params =
        CertificateParams::new(names.iter().map(|s| s.to_string()).collect::<Vec<_>>())
            .expect("leaf params");
    params.distinguished_name.push(DnType::CommonName, names[0]);
    params.use_authority_key_identifier_extension = true;
    params.key_usages = vec![KeyUsagePurpose::DigitalSignature];
    params.extended_key_usages = vec![usage];
    let key = KeyPair::generate().expect("leaf key");
    let cert = params.signed_by(&key, issuer).expect("leaf cert");
    (cert.pem(), key.serialize_pem())
}

fn pki() -> Pki {
    let (ca_pem, issuer) = ca("vla-attc test CA");
    let (server_cert, server_key) = leaf(
        &issuer,
        &["localhost", "127.0.0.1"],
        ExtendedKeyUsagePurpose::ServerAuth,
    );
    let (client_cert, client_key) =
        leaf(&issuer, &["robot-a"], ExtendedKeyUsagePurpose::ClientAuth);
    let (_, rogue_issuer) = ca("rogue CA");
    let (rogue_cert, rogue_key) = leaf(
        &rogue_issuer,
        &["robot-x"],
        ExtendedKeyUsagePurpose::ClientAuth,
    );
    let dir = tempfile::tempdir().expect("tempdir");
    for (name, pem) in [
        ("ca.pem", &ca_pem),
        ("server.pem", &server_cert),
        ("server.key", &server_key),
        ("client.pem", &client_cert),
        ("client.key", &client_key),
    ] {
        std::fs::write(dir.path().join(name), pem).expect("write pem");
    }
    Pki {
        dir,
        ca: ca_pem,
        client_cert,
        client_key,
        rogue_cert,
        rogue_key,
    }
}

impl Pki {
    fn path(&self, name: &str) -> PathBuf {
        self.dir.path().join(name)
    }

    fn tls_files(&self, mtls: bool) -> TlsFiles {
        TlsFiles {
            cert: self.path("server.pem"),
            key: self.path("server.key"),
            client_ca: mtls.then(|| self.path("ca.pem")),
        }
    }

    fn client_tls(&self) -> ClientTlsConfig {
        ClientTlsConfig::new()
            .ca_certificate(Certificate::from_pem(&self.ca))
            .domain_name("localhost")
    }
}

fn tokens() -> Arc<AuthTokens> {
    Arc::new(AuthTokens::parse(TOKENS, Path::new("test-tokens")).expect("tokens"))
}

/// A tiny checkpoint and a server serving it; the directory lives as long as the server.
struct TestServer {
    handle: ServerHandle,
    _dir: tempfile::TempDir,
}

async fn start(tls: Option<TlsFiles>, auth: Option<Arc<AuthTokens>>) -> TestServer {
    let dir = tempfile::tempdir().expect("tempdir");
    write_checkpoint(&MakeTinyOptions {
        kind: PolicyKind::Pi0,
        preset: Preset::Tiny,
        seed: 0,
        out: dir.path().to_path_buf(),
    })
    .expect("make-tiny");
    let path = dir.path().to_path_buf();
    let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind");
    let config = ServerConfig {
        tls,
        auth,
        // The openpi endpoint shares the TLS files and the tokens.
        openpi_listen: Some("127.0.0.1:0".parse().unwrap()),
        ..ServerConfig::default()
    };
    let handle = server::start(listener, config, move || {
        Policy::load(&path, &LoadOptions::default())
    })
    .await
    .expect("server start");
    TestServer { handle, _dir: dir }
}

async fn within<T>(what: &str, f: impl Future<Output = T>) -> T {
    tokio::time::timeout(STEP, f)
        .await
        .unwrap_or_else(|_| panic!("{what} hung for {STEP:?}"))
}

fn endpoint(addr: SocketAddr, tls: Option<ClientTlsConfig>) -> Endpoint {
    let scheme = if tls.is_some() { "https" } else { "http" };
    let e = Endpoint::from_shared(format!("{scheme}://{addr}"))
        .expect("uri")
        .connect_timeout(STEP);
    match tls {
        Some(t) => e.tls_config(t).expect("client tls"),
        None => e,
    }
}

async fn connect(addr: SocketAddr, tls: Option<ClientTlsConfig>) -> Channel {
    within("connect", endpoint(addr, tls).connect())
        .await
        .expect("connect")
}

fn with_token<T>(msg: T, token: Option<&str>) -> tonic::Request<T> {
    let mut req = tonic::Request::new(msg);
    if let Some(t) = token {
        req.metadata_mut().insert(
            "authorization",
            format!("Bearer {t}").parse().expect("metadata"),
        );
    }
    req
}

async fn get_info(
    c: &mut PolicyServiceClient<Channel>,
    token: Option<&str>,
) -> Result<pb::ModelInfo, tonic::Status> {
    within(
        "GetInfo",
        c.get_info(with_token(pb::GetInfoRequest {}, token)),
    )
    .await
    .map(tonic::Response::into_inner)
}

fn act_req(obs: pb::Observation) -> pb::ActRequest {
    pb::ActRequest {
        observation: Some(obs),
        clutch: Some(pb::Clutch {
            mode: pb::ClutchMode::Never as i32,
            ..Default::default()
        }),
        seed: Some(1),
        noise: None,
        sequence: 7,
        keep_context: false,
        rtc: None,
    }
}

async fn act(
    c: &mut PolicyServiceClient<Channel>,
    info: &pb::ModelInfo,
    token: Option<&str>,
) -> Result<pb::ActResponse, tonic::Status> {
    within("Act", c.act(with_token(act_req(observation(info)), token)))
        .await
        .map(tonic::Response::into_inner)
}

fn assert_unauthenticated(r: Result<impl std::fmt::Debug, tonic::Status>, message: &str) {
    let e = r.expect_err("served without a valid token");
    assert_eq!(e.code(), Code::Unauthenticated, "{e:?}");
    assert_eq!(e.message(), message);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bearer_tokens_guard_every_rpc_but_health() {
    let server = start(None, Some(tokens())).await;
    let addr = server.handle.local_addr();
    wait_serving(connect(addr, None).await).await;
    let mut c = PolicyServiceClient::new(connect(addr, None).await);

    // No token, a wrong one, a name instead of a token, another scheme.
    assert_unauthenticated(get_info(&mut c, None).await, MISSING_TOKEN);
    let wrong = "alpha-token-0123456788";
    let r = get_info(&mut c, Some(wrong)).await;
    assert!(!format!("{r:?}").contains(wrong), "the token was echoed");
    assert_unauthenticated(r, INVALID_TOKEN);
    assert_unauthenticated(get_info(&mut c, Some("robot-a")).await, INVALID_TOKEN);
    let mut basic = tonic::Request::new(pb::GetInfoRequest {});
    basic
        .metadata_mut()
        .insert("authorization", format!("Basic {TOKEN_A}").parse().unwrap());
    assert_unauthenticated(
        within("GetInfo", c.get_info(basic))
            .await
            .map(|r| r.into_inner()),
        MISSING_TOKEN,
    );

    // Each token of the file works, for GetInfo and Act.
    for token in [TOKEN_A, TOKEN_B] {
        let info = get_info(&mut c, Some(token))
            .await
            .expect("GetInfo with a token");
        assert_eq!(info.model_type, "pi0");
        let r = act(&mut c, &info, Some(token))
            .await
            .expect("Act with a token");
        assert_eq!(r.sequence, 7);
        let chunk = r.chunk.expect("chunk");
        assert_eq!(
            chunk.values.len(),
            (chunk.horizon * chunk.action_dim) as usize
        );
    }
    let info = get_info(&mut c, Some(TOKEN_A)).await.unwrap();
    assert_unauthenticated(act(&mut c, &info, None).await, MISSING_TOKEN);
    assert_unauthenticated(act(&mut c, &info, Some("nope")).await, INVALID_TOKEN);

    // Refusals do not break the connection: the same channel still serves.
    assert!(get_info(&mut c, Some(TOKEN_B)).await.is_ok());
    within("shutdown", server.handle.shutdown())
        .await
        .expect("clean shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_serves_tls_clients_and_refuses_plaintext_cleanly() {
    let pki = pki();
    let server = start(Some(pki.tls_files(false)), Some(tokens())).await;
    let addr = server.handle.local_addr();
    wait_serving(connect(addr, Some(pki.client_tls())).await).await;

    let mut c = PolicyServiceClient::new(connect(addr, Some(pki.client_tls())).await);
    let info = get_info(&mut c, Some(TOKEN_A))
        .await
        .expect("GetInfo over TLS");
    act(&mut c, &info, Some(TOKEN_B))
        .await
        .expect("Act over TLS");
    assert_unauthenticated(get_info(&mut c, None).await, MISSING_TOKEN);

    // A plaintext client gets an error, not a hang (neither at connect nor at the call).
    for _ in 0..2 {
        let plain = within("plaintext client", async {
            let channel = endpoint(addr, None).connect().await?;
            let mut p = PolicyServiceClient::new(channel);
            p.get_info(with_token(pb::GetInfoRequest {}, Some(TOKEN_A)))
                .await
                .map_err(|s| -> Box<dyn std::error::Error> { Box::new(s) })?;
            Ok::<_, Box<dyn std::error::Error>>(())
        })
        .await;
        let e = plain.expect_err("plaintext was served on a TLS port");
        eprintln!("plaintext client: {e}");
    }

    // A client that trusts another CA refuses the server.
    let (other_ca, _) = ca("another CA");
    let distrust = ClientTlsConfig::new()
        .ca_certificate(Certificate::from_pem(other_ca))
        .domain_name("localhost");
    let r = within("untrusting client", async {
        let channel = endpoint(addr, Some(distrust)).connect().await?;
        PolicyServiceClient::new(channel)
            .get_info(with_token(pb::GetInfoRequest {}, Some(TOKEN_A)))
            .await
            .map_err(|s| -> Box<dyn std::error::Error> { Box::new(s) })?;
        Ok::<_, Box<dyn std::error::Error>>(())
    })
    .await;
    let e = r.expect_err("a certificate from an untrusted CA was accepted");
    eprintln!("untrusting client: {e}");

    // The server keeps serving TLS clients, on the old connection and on new ones.
    assert!(get_info(&mut c, Some(TOKEN_A)).await.is_ok());
    let mut fresh = PolicyServiceClient::new(connect(addr, Some(pki.client_tls())).await);
    assert!(get_info(&mut fresh, Some(TOKEN_B)).await.is_ok());
    within("shutdown", server.handle.shutdown())
        .await
        .expect("clean shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mtls_requires_a_client_certificate_from_the_ca() {
    let pki = pki();
    let server = start(Some(pki.tls_files(true)), None).await;
    let addr = server.handle.local_addr();
    let with_cert = pki
        .client_tls()
        .identity(Identity::from_pem(&pki.client_cert, &pki.client_key));
    wait_serving(connect(addr, Some(with_cert.clone())).await).await;

    let mut c = PolicyServiceClient::new(connect(addr, Some(with_cert.clone())).await);
    let info = get_info(&mut c, None)
        .await
        .expect("GetInfo with a client cert");
    act(&mut c, &info, None)
        .await
        .expect("Act with a client cert");

    let rogue = pki
        .client_tls()
        .identity(Identity::from_pem(&pki.rogue_cert, &pki.rogue_key));
    for (what, tls) in [
        ("no client certificate", pki.client_tls()),
        ("a client certificate of another CA", rogue),
    ] {
        let r = within(what, async {
            let channel = endpoint(addr, Some(tls)).connect().await?;
            PolicyServiceClient::new(channel)
                .get_info(pb::GetInfoRequest {})
                .await
                .map_err(|s| -> Box<dyn std::error::Error> { Box::new(s) })?;
            Ok::<_, Box<dyn std::error::Error>>(())
        })
        .await;
        let e = r.expect_err("served a client without a trusted certificate");
        eprintln!("{what}: {e}");
    }

    assert!(get_info(&mut c, None).await.is_ok());
    within("shutdown", server.handle.shutdown())
        .await
        .expect("clean shutdown");
}

#[tokio::test]
async fn unreadable_or_invalid_tls_files_are_named() {
    let pki = pki();
    let start_err = |tls: TlsFiles| async move {
        let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind");
        let config = ServerConfig {
            tls: Some(tls),
            ..ServerConfig::default()
        };
        match server::start(listener, config, || panic!("the model must not load")).await {
            Ok(_) => panic!("started with bad TLS files"),
            Err(e) => e.to_string(),
        }
    };

    let mut files = pki.tls_files(true);
    files.cert = pki.path("missing-cert.pem");
    let msg = start_err(files).await;
    assert!(
        msg.contains("missing-cert.pem") && msg.contains("certificate"),
        "{msg}"
    );

    let mut files = pki.tls_files(false);
    files.key = pki.path("missing.key");
    let msg = start_err(files).await;
    assert!(
        msg.contains("missing.key") && msg.contains("private key"),
        "{msg}"
    );

    let mut files = pki.tls_files(true);
    files.client_ca = Some(pki.path("missing-ca.pem"));
    let msg = start_err(files).await;
    assert!(
        msg.contains("missing-ca.pem") && msg.contains("client CA"),
        "{msg}"
    );

    let garbage = pki.path("garbage.pem");
    std::fs::write(&garbage, "not a certificate\n").unwrap();
    let mut files = pki.tls_files(false);
    files.cert = garbage.clone();
    let msg = start_err(files).await;
    assert!(
        msg.contains("garbage.pem") && msg.contains("server.key"),
        "{msg}"
    );
    eprintln!("{msg}");
}

/// Contexts are bound to the caller's identity: another token's caller gets NOT_FOUND for
/// Sample, Compare and Release, exactly as for an unknown id; the owner keeps using it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn another_identity_gets_not_found_for_a_context() {
    let server = start(None, Some(tokens())).await;
    let addr = server.handle.local_addr();
    wait_serving(connect(addr, None).await).await;
    let mut c = PolicyServiceClient::new(connect(addr, None).await);
    let info = get_info(&mut c, Some(TOKEN_A)).await.expect("GetInfo");
    let prefill = pb::PrefillRequest {
        observation: Some(observation(&info)),
    };
    let id = c
        .prefill(with_token(prefill, Some(TOKEN_A)))
        .await
        .expect("Prefill as A")
        .into_inner()
        .context_id;
    let sample = |token| {
        with_token(
            pb::SampleRequest {
                context_id: id.clone(),
                num_samples: 2,
                num_steps: 0,
                seed: Some(1),
                noise: None,
                rtc: None,
            },
            Some(token),
        )
    };
    let err = c.sample(sample(TOKEN_B)).await.unwrap_err();
    assert_eq!(err.code(), tonic::Code::NotFound, "{err:?}");
    let release = |token| {
        with_token(
            pb::ReleaseRequest {
                context_id: id.clone(),
            },
            Some(token),
        )
    };
    let err = c.release(release(TOKEN_B)).await.unwrap_err();
    assert_eq!(err.code(), tonic::Code::NotFound, "{err:?}");
    c.sample(sample(TOKEN_A)).await.expect("the owner samples");
    c.release(release(TOKEN_A))
        .await
        .expect("the owner releases");
    let err = c.sample(sample(TOKEN_A)).await.unwrap_err();
    assert_eq!(err.code(), tonic::Code::NotFound, "{err:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_load_tester_speaks_mtls_and_bearer_tokens() {
    use vla_attc::loadtest::connect::{ClientTls, Target};
    use vla_attc::loadtest::{self, Plan, SourceSpec};
    let pki = pki();
    let server = start(Some(pki.tls_files(true)), Some(tokens())).await;
    let addr = server.handle.local_addr();
    let tls = ClientTls {
        ca: Some(pki.path("ca.pem")),
        cert: Some(pki.path("client.pem")),
        key: Some(pki.path("client.key")),
        domain: Some("localhost".into()),
    };
    let target = |token: &str| {
        Target::new(&format!("https://{addr}"), &tls, Some(token.into()), STEP).unwrap()
    };
    let plan = Plan {
        modes: vec![pb::ClutchMode::Never],
        hz: None,
        max_steps: Some(2),
        duration: Duration::from_secs(120),
        wait_ready: Duration::from_secs(300),
        live_every: None,
        ..Plan::default()
    };
    let source = || SourceSpec::Synthetic {
        instruction: "pick up the red cube".into(),
    };
    let report = loadtest::run(target(TOKEN_A), source(), &plan, None)
        .await
        .unwrap();
    let run = &report.runs[0];
    assert_eq!((run.sent, run.answered, run.errors), (2, 2, 0), "{run:#?}");
    assert!(report.target.starts_with("https://"));
    let e = loadtest::run(target("not-a-token"), source(), &plan, None)
        .await
        .unwrap_err();
    assert!(format!("{e:#}").contains("UNAUTHENTICATED"), "{e:#}");
}

/// A websocket upgrade to the openpi endpoint, over TLS when `ca` is given, with an
/// `authorization` header when `auth` is: the first frame (the metadata) or the HTTP status
/// of the refusal.
async fn openpi_connect(
    addr: SocketAddr,
    ca: Option<&str>,
    auth: Option<&str>,
) -> Result<Vec<u8>, u16> {
    use futures_util::StreamExt;
    use tokio_tungstenite::tungstenite::client::IntoClientRequest;
    use tokio_tungstenite::tungstenite::{Error, Message};
    let scheme = if ca.is_some() { "wss" } else { "ws" };
    let mut req = format!("{scheme}://localhost:{}/", addr.port())
        .into_client_request()
        .expect("request");
    if let Some(a) = auth {
        req.headers_mut()
            .insert("authorization", a.parse().expect("header"));
    }
    let tcp = within("tcp connect", tokio::net::TcpStream::connect(addr))
        .await
        .expect("tcp");
    let result = match ca {
        None => within("ws connect", tokio_tungstenite::client_async(req, tcp))
            .await
            .map(|(ws, _)| ws),
        Some(ca) => {
            let mut roots = rustls::RootCertStore::empty();
            for cert in rustls::pki_types::pem::PemObject::pem_slice_iter(ca.as_bytes()) {
                roots.add(cert.expect("ca pem")).expect("root");
            }
            #[allow(deprecated)]
            let provider = Arc::new(rustls::crypto::ring::default_provider());
            let config = rustls::ClientConfig::builder_with_provider(provider)
                .with_safe_default_protocol_versions()
                .expect("versions")
                .with_root_certificates(roots)
                .with_no_client_auth();
            let name = rustls::pki_types::ServerName::try_from("localhost").expect("name");
            let tls = within(
                "tls handshake",
                tokio_rustls::TlsConnector::from(Arc::new(config)).connect(name, tcp),
            )
            .await
            .expect("tls handshake");
            let (ws, _) =
                match within("wss connect", tokio_tungstenite::client_async(req, tls)).await {
                    Ok(ok) => ok,
                    Err(Error::Http(r)) => return Err(r.status().as_u16()),
                    Err(e) => panic!("wss: {e}"),
                };
            let mut ws = ws;
            return match within("metadata", ws.next()).await {
                Some(Ok(Message::Binary(b))) => Ok(b.to_vec()),
                other => panic!("no metadata frame: {other:?}"),
            };
        }
    };
    let mut ws = match result {
        Ok(ws) => ws,
        Err(Error::Http(r)) => return Err(r.status().as_u16()),
        Err(e) => panic!("ws: {e}"),
    };
    match within("metadata", ws.next()).await {
        Some(Ok(Message::Binary(b))) => Ok(b.to_vec()),
        other => panic!("no metadata frame: {other:?}"),
    }
}

/// The openpi endpoint: with tokens, no token and a wrong token are refused (HTTP 401),
/// `Api-Key <token>` (openpi-client's `api_key`) and `Bearer <token>` are served; with the
/// TLS files it serves wss only.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_openpi_endpoint_needs_a_token_and_serves_wss() {
    let server = start(None, Some(tokens())).await;
    let grpc = server.handle.local_addr();
    wait_serving(connect(grpc, None).await).await;
    let addr = server.handle.openpi_addr().expect("openpi");
    assert_eq!(openpi_connect(addr, None, None).await, Err(401));
    assert_eq!(
        openpi_connect(addr, None, Some("Api-Key not-a-token")).await,
        Err(401)
    );
    assert_eq!(
        openpi_connect(addr, None, Some(&format!("Basic {TOKEN_A}"))).await,
        Err(401)
    );
    let meta = openpi_connect(addr, None, Some(&format!("Api-Key {TOKEN_A}")))
        .await
        .expect("served with the right api key");
    assert!(!meta.is_empty());
    assert!(
        openpi_connect(addr, None, Some(&format!("Bearer {TOKEN_B}")))
            .await
            .is_ok()
    );
    server.handle.shutdown().await.expect("shutdown");

    let pki = pki();
    let server = start(Some(pki.tls_files(false)), Some(tokens())).await;
    wait_serving(connect(server.handle.local_addr(), Some(pki.client_tls())).await).await;
    let addr = server.handle.openpi_addr().expect("openpi");
    assert_eq!(openpi_connect(addr, Some(&pki.ca), None).await, Err(401));
    assert!(
        openpi_connect(addr, Some(&pki.ca), Some(&format!("Api-Key {TOKEN_A}")))
            .await
            .is_ok()
    );
    // Plain ws to the TLS endpoint gets no websocket.
    let tcp = tokio::net::TcpStream::connect(addr).await.expect("tcp");
    let plain = within(
        "plain ws to wss",
        tokio_tungstenite::client_async(format!("ws://localhost:{}/", addr.port()), tcp),
    )
    .await;
    assert!(plain.is_err());
    server.handle.shutdown().await.expect("shutdown");
}
