//! Who calls and until when: the [`Caller`] of a request, from its metadata.
//!
//! - The owner is the [`Identity`] the auth layer put in the request's extensions (none
//!   when auth is off); contexts are bound to it.
//! - The deadline comes from the `grpc-timeout` header, counted from [`ReceivedAt`] (set
//!   by the outermost layer of our stack, when the request arrived) and shortened by a
//!   margin: tonic's own timeout fires at the exact deadline and answers CANCELLED, so ours
//!   must fire first for the client to see DEADLINE_EXCEEDED, and the answer must still
//!   reach a client whose clock started before ours, from a server whose timer may wake
//!   late while the model keeps every core busy (2 ms was too little on 2 busy cores).

use std::time::{Duration, Instant};

use tonic::{Request, Status};

use crate::auth::Identity;
use crate::engine::Caller;
use crate::telemetry::Frontend;

/// When the request reached the server (a request extension).
#[derive(Debug, Clone, Copy)]
pub struct ReceivedAt(pub Instant);

/// Stamps [`ReceivedAt`] on an incoming request (a `tower::util::MapRequestLayer` fn).
pub fn stamp<B>(mut req: http::Request<B>) -> http::Request<B> {
    req.extensions_mut().insert(ReceivedAt(Instant::now()));
    req
}

/// How much earlier than the client's deadline our work stops (see the module docs): a
/// tenth of the timeout, at least 2 ms and at most 50 ms (never over half the timeout).
fn margin(timeout: Duration) -> Duration {
    (timeout / 10)
        .clamp(Duration::from_millis(2), Duration::from_millis(50))
        .min(timeout / 2)
}

/// The caller of `req`; an unparsable `grpc-timeout` is INVALID_ARGUMENT.
pub fn of<T>(req: &Request<T>) -> Result<Caller, Status> {
    let owner = req.extensions().get::<Identity>().map(|i| i.0.clone());
    let received = req
        .extensions()
        .get::<ReceivedAt>()
        .map_or_else(Instant::now, |r| r.0);
    let deadline = match req.metadata().get("grpc-timeout") {
        None => None,
        Some(v) => {
            let timeout = v.to_str().ok().and_then(parse_timeout).ok_or_else(|| {
                Status::invalid_argument(
                    "grpc-timeout: must be 1 to 8 digits and a unit of H, M, S, m, u or n",
                )
            })?;
            Some(received + timeout.saturating_sub(margin(timeout)))
        }
    };
    Ok(Caller {
        owner,
        deadline,
        frontend: Frontend::Grpc,
        peer: req.remote_addr().map(|a| a.ip()),
    })
}

/// Parses a gRPC `TimeoutValue TimeoutUnit` (e.g. `100m`, `5S`).
pub(crate) fn parse_timeout(s: &str) -> Option<Duration> {
    let split = s.len().checked_sub(1)?;
    let (digits, unit) = (s.get(..split)?, s.get(split..)?);
    if digits.is_empty() || digits.len() > 8 || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    let n: u64 = digits.parse().ok()?;
    Some(match unit {
        "H" => Duration::from_secs(n * 3600),
        "M" => Duration::from_secs(n * 60),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timeouts_parse_per_the_grpc_spec() {
        assert_eq!(parse_timeout("100m"), Some(Duration::from_millis(100)));
        assert_eq!(parse_timeout("5S"), Some(Duration::from_secs(5)));
        assert_eq!(parse_timeout("2M"), Some(Duration::from_secs(120)));
        assert_eq!(parse_timeout("1H"), Some(Duration::from_secs(3600)));
        assert_eq!(parse_timeout("250u"), Some(Duration::from_micros(250)));
        assert_eq!(
            parse_timeout("99999999n"),
            Some(Duration::from_nanos(99_999_999))
        );
        for bad in ["", "m", "100", "123456789m", "1x", "-1m", "1.5S", "1é"] {
            assert_eq!(parse_timeout(bad), None, "{bad:?}");
        }
    }

    #[test]
    fn the_deadline_is_a_little_before_the_clients() {
        let mut req = Request::new(());
        let t0 = Instant::now();
        req.extensions_mut().insert(ReceivedAt(t0));
        req.metadata_mut()
            .insert("grpc-timeout", "100m".parse().unwrap());
        req.extensions_mut().insert(Identity("alice".into()));
        let c = of(&req).unwrap();
        assert_eq!(c.deadline, Some(t0 + Duration::from_millis(90)));
        assert_eq!(c.owner.as_deref(), Some("alice"));

        let mut bad = Request::new(());
        bad.metadata_mut()
            .insert("grpc-timeout", "soon".parse().unwrap());
        let e = of(&bad).unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
        assert!(e.message().starts_with("grpc-timeout"));
        assert_eq!(
            of(&Request::new(())).unwrap(),
            Caller::of(crate::telemetry::Frontend::Grpc)
        );
    }

    #[test]
    fn the_margin_is_a_tenth_within_2_to_50_ms_and_at_most_half() {
        let ms = Duration::from_millis;
        for (timeout, want) in [
            (ms(100), ms(10)),
            (ms(10), ms(2)),
            (ms(3), Duration::from_micros(1500)),
            (ms(5000), ms(50)),
        ] {
            assert_eq!(margin(timeout), want, "{timeout:?}");
        }
    }
}
