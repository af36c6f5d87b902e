//! [`PolicyApi`]: the `vla_attc.v1.PolicyService` handlers.
//!
//! Invariant: handlers are thin: validate ([`super::validate`]), call the
//! [`Engine`], convert back ([`super::convert`]); every error leaves through
//! `From<EngineError> for Status`. Before the engine is loaded and warmed up, and once
//! shutdown has begun, every RPC answers UNAVAILABLE.

use std::pin::Pin;
use std::sync::{Arc, OnceLock};

use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::Stream;
use tonic::{Request, Response, Status, Streaming};
use tracing::Instrument;

use super::pb::policy_service_server::PolicyService;
use super::{caller, control, convert, pb, validate};
use crate::engine::error::EngineError;
use crate::engine::Engine;
use crate::shutdown::{Busy, InFlight};
use crate::telemetry::{Frontend, Metrics};

/// The service implementation.
pub struct PolicyApi {
    engine: Arc<OnceLock<Engine>>,
    shutting_down: watch::Receiver<bool>,
    max_message_bytes: usize,
    metrics: Arc<Metrics>,
    in_flight: InFlight,
}

impl PolicyApi {
    /// A service that answers UNAVAILABLE until `engine` is set and while
    /// `shutting_down` is true; it counts handled RPCs and open sessions in `in_flight`
    /// (for the shutdown drain) and records Control sessions in `metrics`.
    pub fn new(
        engine: Arc<OnceLock<Engine>>,
        shutting_down: watch::Receiver<bool>,
        max_message_bytes: usize,
        metrics: Arc<Metrics>,
        in_flight: InFlight,
    ) -> Self {
        PolicyApi {
            engine,
            shutting_down,
            max_message_bytes,
            metrics,
            in_flight,
        }
    }

    /// The engine, and the in-flight guard the call holds while it runs.
    fn engine(&self) -> Result<(&Engine, Busy), Status> {
        if *self.shutting_down.borrow() {
            return Err(EngineError::Unavailable(
                "the server is shutting down; retry on another replica".into(),
            )
            .into());
        }
        let engine = self.engine.get().ok_or_else(|| {
            Status::from(EngineError::Unavailable(
                "the model is still loading; watch the health service".into(),
            ))
        })?;
        Ok((engine, self.in_flight.enter()))
    }
}

type ActStream = Pin<Box<dyn Stream<Item = Result<pb::ActResponse, Status>> + Send + 'static>>;

#[tonic::async_trait]
impl PolicyService for PolicyApi {
    async fn get_info(
        &self,
        request: Request<pb::GetInfoRequest>,
    ) -> Result<Response<pb::ModelInfo>, Status> {
        let pb::GetInfoRequest {} = request.into_inner();
        let (engine, _busy) = self.engine()?;
        Ok(Response::new(convert::model_info(
            engine.info(),
            self.max_message_bytes,
        )))
    }

    #[tracing::instrument(name = "Prefill", skip_all, fields(rpc = "Prefill"))]
    async fn prefill(
        &self,
        request: Request<pb::PrefillRequest>,
    ) -> Result<Response<pb::PrefillResponse>, Status> {
        let (engine, _busy) = self.engine()?;
        let caller = caller::of(&request)?;
        let req = validate::prefill(request.into_inner(), engine.info())?;
        let out = engine.prefill(req, &caller).await?;
        Ok(Response::new(out.into()))
    }

    #[tracing::instrument(name = "Sample", skip_all, fields(rpc = "Sample"))]
    async fn sample(
        &self,
        request: Request<pb::SampleRequest>,
    ) -> Result<Response<pb::SampleResponse>, Status> {
        let (engine, _busy) = self.engine()?;
        let caller = caller::of(&request)?;
        let req = validate::sample(request.into_inner(), engine.info())?;
        let out = engine.sample(req, &caller).await?;
        Ok(Response::new(out.into()))
    }

    #[tracing::instrument(name = "Compare", skip_all, fields(rpc = "Compare"))]
    async fn compare(
        &self,
        request: Request<pb::CompareRequest>,
    ) -> Result<Response<pb::CompareResponse>, Status> {
        let (engine, _busy) = self.engine()?;
        let caller = caller::of(&request)?;
        let req = validate::compare(request.into_inner(), engine.info())?;
        let out = engine.compare(req, &caller).await?;
        Ok(Response::new(out.into()))
    }

    #[tracing::instrument(
        name = "Act",
        skip_all,
        fields(rpc = "Act", sequence, mode, deliberated)
    )]
    async fn act(
        &self,
        request: Request<pb::ActRequest>,
    ) -> Result<Response<pb::ActResponse>, Status> {
        let (engine, _busy) = self.engine()?;
        let caller = caller::of(&request)?;
        let v = validate::act(request.into_inner(), engine, None)?;
        let span = tracing::Span::current();
        span.record("sequence", v.sequence);
        span.record("mode", v.request.clutch().mode.as_str());
        let out = engine.act(v.request, &caller).await?;
        span.record("deliberated", out.deliberation.triggered);
        Ok(Response::new(convert::act_response(out, v.sequence, 0)))
    }

    type ControlStream = ActStream;

    /// A robot session (see [`control`]); a per-call deadline does not apply to a stream.
    async fn control(
        &self,
        request: Request<Streaming<pb::ActRequest>>,
    ) -> Result<Response<Self::ControlStream>, Status> {
        let (engine, busy) = self.engine()?;
        let engine = engine.clone();
        let caller = caller::of(&request)?;
        let caller = crate::engine::Caller {
            deadline: None,
            frontend: Frontend::Control,
            ..caller
        };
        let (tx, rx) = mpsc::channel(2);
        let shutting_down = self.shutting_down.clone();
        let hooks = control::Hooks::new(Arc::clone(&self.metrics));
        let span = tracing::info_span!("Control", rpc = "Control");
        tokio::spawn(
            async move {
                let _busy = busy;
                control::run(
                    engine,
                    caller,
                    request.into_inner(),
                    tx,
                    shutting_down,
                    hooks,
                )
                .await;
            }
            .instrument(span),
        );
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    #[tracing::instrument(name = "Release", skip_all, fields(rpc = "Release"))]
    async fn release(
        &self,
        request: Request<pb::ReleaseRequest>,
    ) -> Result<Response<pb::ReleaseResponse>, Status> {
        let (engine, _busy) = self.engine()?;
        let caller = caller::of(&request)?;
        let id = validate::release(request.into_inner())?;
        engine.release(&id, &caller).await?;
        Ok(Response::new(pb::ReleaseResponse {}))
    }
}
