from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
import numpy.typing as npt

__version__: str

class EwamError(ValueError): ...

def adapter_info(adapter: Optional[str] = ..., precision: Optional[str] = ...) -> Dict[str, Any]: ...
def infer(
    weights: str,
    inputs: Dict[str, npt.ArrayLike],
    *,
    steps: int = ...,
    seed: int = ...,
    attention_allocation: bool = ...,
    intervene: Sequence[str] = ...,
    rtc: Optional[str] = ...,
    rtc_horizon: Optional[int] = ...,
    rtc_beta: Optional[float] = ...,
    precision: Optional[str] = ...,
    adapter: Optional[str] = ...,
    cpu: bool = ...,
) -> Dict[str, np.ndarray]: ...
def probe(
    weights: str,
    inputs: Dict[str, npt.ArrayLike],
    *,
    steps: int = ...,
    seed: int = ...,
    stages: Optional[str] = ...,
    intervene: Sequence[str] = ...,
    capture: Optional[str] = ...,
    inject: Optional[Dict[str, Any]] = ...,
    precision: Optional[str] = ...,
    adapter: Optional[str] = ...,
) -> Dict[str, Any]: ...

def vl(
    checkpoint: str,
    images: Sequence[npt.NDArray[np.uint8]],
    prompt: str,
    *,
    generate: Optional[int] = ...,
    precision: Optional[str] = ...,
    adapter: Optional[str] = ...,
) -> Dict[str, np.ndarray]: ...
def vae_encode(
    vae: str,
    image: npt.NDArray[np.uint8],
    *,
    height: Optional[int] = ...,
    width: Optional[int] = ...,
    precision: Optional[str] = ...,
    adapter: Optional[str] = ...,
) -> Dict[str, np.ndarray]: ...
def vae_decode(
    vae: str,
    latent: npt.ArrayLike,
    *,
    precision: Optional[str] = ...,
    adapter: Optional[str] = ...,
) -> np.ndarray: ...

def tune(
    weights: str,
    *,
    batch: Sequence[int] = ...,
    vl_tokens: int = ...,
    full: bool = ...,
    precision: Optional[str] = ...,
    adapter: Optional[str] = ...,
) -> Dict[str, Any]: ...

class Policy:
    def __init__(
        self,
        weights: Optional[str] = ...,
        *,
        bundle: Optional[str] = ...,
        vl: Optional[str] = ...,
        steps: int = ...,
        precision: Optional[str] = ...,
        seed: int = ...,
        check_weights: bool = ...,
        max_batch: int = ...,
        batch_window_ms: float = ...,
        vl_tokens: Optional[int] = ...,
        adapter: Optional[str] = ...,
    ) -> None: ...
    def infer(self, obs: Dict[str, Any]) -> Dict[str, Any]: ...
    def infer_batch(self, observations: List[Dict[str, Any]]) -> List[Dict[str, Any]]: ...
    @property
    def metadata(self) -> Dict[str, Any]: ...
    def reset(self) -> None: ...
    def counts(self) -> Tuple[int, int]: ...
