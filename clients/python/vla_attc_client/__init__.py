"""Python client for vla-attc: PI0 / PI0.5 robot policies with adaptive test-time compute.

    from vla_attc_client import PolicyClient
    client = PolicyClient("localhost:50051")
    r = client.act({"observation.images.base_0_rgb": image, "observation.state": state,
                    "task": "pick up the red block"}, mode="auto")
    r.actions                      # float32 [horizon, action_dim], robot units
    with client.session(control_hz=10) as s:
        s.observe(obs)             # never blocks: the newest observation wins
        a = s.next_action()        # float32 [action_dim], or None when the queue ran dry
"""

from .client import SERVICE_NAME, ActOptions, PolicyClient
from .errors import (
    Cancelled,
    DeadlineExceeded,
    FailedPrecondition,
    Internal,
    InvalidArgument,
    NotFound,
    PermissionDenied,
    PolicyError,
    ResourceExhausted,
    Unauthenticated,
    Unavailable,
)
from .observation import build_observation
from .results import (
    ActResult,
    Clutch,
    Deliberation,
    ModelInfo,
    PrefillResult,
    RtcReport,
    SampleResult,
    SessionStats,
    Timing,
)
from .session import ActionQueue, Session

__version__ = "0.1.0"

__all__ = [
    "PolicyClient",
    "Session",
    "ActOptions",
    "ActionQueue",
    "SERVICE_NAME",
    "build_observation",
    # results
    "ActResult",
    "Clutch",
    "Deliberation",
    "ModelInfo",
    "PrefillResult",
    "RtcReport",
    "SampleResult",
    "SessionStats",
    "Timing",
    # errors
    "PolicyError",
    "InvalidArgument",
    "FailedPrecondition",
    "ResourceExhausted",
    "DeadlineExceeded",
    "Unavailable",
    "Unauthenticated",
    "PermissionDenied",
    "NotFound",
    "Internal",
    "Cancelled",
]
