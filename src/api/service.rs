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
use tracing::Instrument;
use tonic::{Request, Response, Status, Streaming};

use super::metrics::Metrics;
use super::pb::policy_service_server::PolicyService;
use super::{caller, control, convert, pb, validate};
use crate::engine::error::EngineError;
use crate::engine::service::Engine;

/// The service implementation.
pub struct PolicyApi {
    engine: Arc<OnceLock<Engine>>,
    shutting_down: watch::Receiver<bool>,
    max_message_bytes: usize,
    metrics: Arc<Metrics>,
}

impl PolicyApi {
    /// A service that answers UNAVAILABLE until `engine` is set and while
    /// `shutting_down` is true.
    pub fn new(
        engine: Arc<OnceLock<Engine>>,
        shutting_down: watch::Receiver<bool>,
        max_message_bytes: usize,
    ) -> Self {
        PolicyApi {
            engine,
            shutting_down,
            max_message_bytes,
            metrics: Metrics::new(""),
        }
    }

    /// Records Act steps and stage timings in `metrics` (instead of a private registry).
    pub fn with_metrics(mut self, metrics: Arc<Metrics>) -> Self {
        self.metrics = metrics;
        self
    }

    fn engine(&self) -> Result<&Engine, Status> {
        if *self.shutting_down.borrow() {
            return Err(EngineError::Unavailable("the server is shutting down".into()).into());
        }
        self.engine.get().ok_or_else(|| {
            EngineError::Unavailable("the model is still loading; watch the health service".into())
                .into()
        })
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
        let engine = self.engine()?;
        Ok(Response::new(convert::model_info(
            engine.info(),
            self.max_message_bytes,
        )))
    }

    #[tracing::instrument(name = "Prefill", skip_all)]
    async fn prefill(
        &self,
        request: Request<pb::PrefillRequest>,
    ) -> Result<Response<pb::PrefillResponse>, Status> {
        let engine = self.engine()?;
        let caller = caller::of(&request)?;
        let valid = validate::prefill(request.into_inner(), engine.info())?;
        let out = engine.prefill(valid.observation, &caller).await?;
        self.metrics.record_timing(&out.timing);
        Ok(Response::new(out.into()))
    }

    #[tracing::instrument(name = "Sample", skip_all)]
    async fn sample(
        &self,
        request: Request<pb::SampleRequest>,
    ) -> Result<Response<pb::SampleResponse>, Status> {
        let engine = self.engine()?;
        let caller = caller::of(&request)?;
        let v = validate::sample(request.into_inner(), engine.info())?;
        let out = engine
            .sample(&v.context_id, v.num_samples, v.num_steps, v.noise, &caller)
            .await?;
        self.metrics.record_timing(&out.timing);
        Ok(Response::new(out.into()))
    }

    #[tracing::instrument(name = "Compare", skip_all)]
    async fn compare(
        &self,
        request: Request<pb::CompareRequest>,
    ) -> Result<Response<pb::CompareResponse>, Status> {
        let engine = self.engine()?;
        let caller = caller::of(&request)?;
        let v = validate::compare(request.into_inner(), engine.info())?;
        let out = engine
            .compare(&v.context_id, v.pairs, v.symmetric, &caller)
            .await?;
        self.metrics.record_timing(&out.timing);
        Ok(Response::new(out.into()))
    }

    #[tracing::instrument(name = "Act", skip_all)]
    async fn act(
        &self,
        request: Request<pb::ActRequest>,
    ) -> Result<Response<pb::ActResponse>, Status> {
        let engine = self.engine()?;
        let caller = caller::of(&request)?;
        let v = validate::act(request.into_inner(), engine.info())?;
        let mode = v.options.mode;
        let out = engine.act(v.observation, v.options, &caller).await?;
        self.metrics.record_act(mode, &out);
        Ok(Response::new(convert::act_response(out, v.sequence, 0)))
    }

    type ControlStream = ActStream;

    /// A robot session (see [`control`]); a per-call deadline does not apply to a stream.
    async fn control(
        &self,
        request: Request<Streaming<pb::ActRequest>>,
    ) -> Result<Response<Self::ControlStream>, Status> {
        let engine = self.engine()?.clone();
        let caller = caller::of(&request)?;
        let caller = crate::engine::service::Caller {
            deadline: None,
            ..caller
        };
        let (tx, rx) = mpsc::channel(2);
        let span = tracing::info_span!("Control");
        tokio::spawn(
            control::run(
                engine,
                caller,
                request.into_inner(),
                tx,
                self.shutting_down.clone(),
                control::Hooks::new(Arc::clone(&self.metrics)),
            )
            .instrument(span),
        );
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    #[tracing::instrument(name = "Release", skip_all)]
    async fn release(
        &self,
        request: Request<pb::ReleaseRequest>,
    ) -> Result<Response<pb::ReleaseResponse>, Status> {
        let engine = self.engine()?;
        let caller = caller::of(&request)?;
        let v = validate::release(request.into_inner())?;
        engine.release(&v.context_id, &caller).await?;
        Ok(Response::new(pb::ReleaseResponse {}))
    }
}
