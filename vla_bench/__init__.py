"""vla-bench: one harness for CALVIN, LIBERO and SimplerEnv evaluations of VLA policies."""

__version__ = "0.1.0"

from vla_bench.types import (  # noqa: E402,F401
    ActionSpec,
    EpisodeResult,
    EpisodeSpec,
    EvalProtocol,
    Observation,
    StepResult,
    SubtaskResult,
    VlaBenchError,
)
