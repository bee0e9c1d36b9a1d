"""ewam: the ewam-wgpu engine in this Python process.

The engine runs EWAM world-action policies on any Vulkan, Metal or DX12 GPU
(or a software Vulkan driver). Everything here is the Rust engine's own
code; this package adds only the ``Policy`` class around it, which is an
``openpi_client.base_policy.BasePolicy`` when openpi-client is installed, so
openpi's ``ActionChunkBroker`` and runtime take it as it is.

    import ewam
    policy = ewam.Policy("policy.safetensors", steps=5)
    reply = policy.infer({"vl/hidden": hidden, "video/cond_latent": latent})
    reply["actions"]                      # [chunk, action_dim] float32

Errors of the engine (bad input, bad files, device failures) raise
``ewam.EwamError``, a ``ValueError`` whose message names the field, tensor,
shape or adapter limit at fault.
"""

from __future__ import annotations

from typing import Any, Dict, List, Optional

from ._ewam import (
    EwamError,
    PolicyCore as _PolicyCore,
    __version__,
    adapter_info,
    infer,
    probe,
    tune,
    vae_decode,
    vae_encode,
    vl,
)

try:  # openpi's runtime and ActionChunkBroker take any BasePolicy.
    from openpi_client.base_policy import BasePolicy as _Base
except ImportError:  # pragma: no cover - exercised without openpi-client
    _Base = object

__all__ = [
    "EwamError",
    "Policy",
    "adapter_info",
    "infer",
    "probe",
    "vl",
    "vae_encode",
    "vae_decode",
    "tune",
    "__version__",
]


class Policy(_Base):  # type: ignore[misc, valid-type]
    """A policy served in this process, exactly as ``ewam serve`` serves it.

    ``infer`` takes and returns what the server takes and returns (openpi's
    observation keys, numpy arrays and ``prompt``; ``actions``, ``phase``,
    ``server_timing`` and, on request, ``attention/allocation``). Calls from
    several threads are queued for one GPU worker that batches those that
    arrive together (``max_batch``, ``batch_window_ms``); the GIL is released
    while the engine works.

    Give ``weights`` (a policy file; ``vl`` adds a Qwen3-VL checkpoint for
    pixel observations) or ``bundle`` (a directory with the policy, Qwen3-VL
    and the Wan2.2 VAE). ``seed`` is the noise seed of observations that
    carry no ``seed`` key. ``precision`` is ``"f32"`` or ``"f16"`` (default:
    f16 where the adapter has matrix units).
    """

    def __init__(
        self,
        weights: Optional[str] = None,
        *,
        bundle: Optional[str] = None,
        vl: Optional[str] = None,
        steps: int = 5,
        precision: Optional[str] = None,
        seed: int = 0,
        check_weights: bool = False,
        max_batch: int = 8,
        batch_window_ms: float = 2.0,
        vl_tokens: Optional[int] = None,
        adapter: Optional[str] = None,
    ) -> None:
        self._core = _PolicyCore(
            weights,
            bundle=bundle,
            vl=vl,
            steps=steps,
            precision=precision,
            seed=seed,
            check_weights=check_weights,
            max_batch=max_batch,
            batch_window_ms=batch_window_ms,
            vl_tokens=vl_tokens,
            adapter=adapter,
        )

    def infer(self, obs: Dict[str, Any]) -> Dict[str, Any]:
        """One observation -> the server's reply for it."""
        return self._core.infer(obs)

    def infer_batch(self, observations: List[Dict[str, Any]]) -> List[Dict[str, Any]]:
        """Several observations in one forward pass (per group of observations
        that can share one, as the server groups them); replies in order."""
        return self._core.infer_batch(list(observations))

    @property
    def metadata(self) -> Dict[str, Any]:
        """The metadata map a WebSocket client of ``ewam serve`` receives."""
        return self._core.metadata()

    def reset(self) -> None:
        """Start a new episode. The engine keeps no state between calls (real-
        time chunking reads its prefix from each observation), so there is
        nothing to clear."""

    def counts(self) -> tuple:
        """(requests answered, forward passes run) so far."""
        return self._core.counts()
