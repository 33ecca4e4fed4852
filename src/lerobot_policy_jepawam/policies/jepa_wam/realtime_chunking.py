"""Real-time chunking (RTC) for the DiT action expert, with LeRobot's `RTCProcessor` doing the guidance.

While a robot executes the previous chunk, the next one is inferred; the actions executed during that
inference (`inference_delay` of them) are already fixed, so the new chunk is inpainted to follow the
previous chunk's unexecuted tail (`prev_chunk_left_over`): fully over the delay, with decaying weight up to
`execution_horizon`, freely after it. `lerobot-rollout --inference.type=rtc` drives this through
`predict_action_chunk(batch, inference_delay=, prev_chunk_left_over=)`, as it drives pi05.

LeRobot's processor works in openpi's flow time (s = 1 is noise, s = 0 is data, x_{s-ds} = x_s - ds v_pi); the
DiT's is the reverse (t = 0 noise, t = 1 data), so s = 1 - t and v_pi = -v. Its clean estimate
x_s - s v_pi = x_t + (1 - t) v is the predicted chunk under both of the DiT's objectives: under x-prediction
`FlowMatchingActionExpert.velocity` derives v from the predicted chunk, which the estimate returns exactly.

The leftover arrives as the policy produced it, before the postprocessor (the engine's queue keeps that copy),
so it is in the normalised space the DiT samples in and needs no conversion here.
"""

from collections.abc import Callable
from typing import TypedDict

import torch
from lerobot.policies.rtc.modeling_rtc import RTCProcessor
from torch import Tensor

Velocity = Callable[[Tensor], Tensor]


class PrefixGuidance:
    """One chunk's RTC guidance, called by the Euler loop in place of the DiT's plain velocity."""

    def __init__(self, processor: RTCProcessor, prev_chunk_left_over: Tensor, inference_delay: int,
                 execution_horizon: int | None = None):
        self.processor = processor
        self.prev = prev_chunk_left_over.float()
        self.delay = inference_delay
        self.horizon = execution_horizon

    def __call__(self, velocity: Velocity, x: Tensor, t: float) -> Tensor:
        """The guided velocity at DiT time `t`, in the DiT's convention and in `x`'s dtype."""
        def pi_velocity(x_s: Tensor) -> Tensor:
            # RTCProcessor takes no gradient through the denoiser (only through its clean estimate), so the DiT
            # runs without building a graph.
            with torch.no_grad():
                return -velocity(x_s.to(x.dtype)).float()

        guided = self.processor.denoise_step(x.float(), self.prev.to(x.device), self.delay, 1.0 - t, pi_velocity,
                                             execution_horizon=self.horizon)
        return (-guided).to(x.dtype)


class RTCArguments(TypedDict, total=False):
    """What LeRobot's RTC engine passes to `predict_action_chunk` (pi05's `ActionSelectKwargs`)."""

    inference_delay: int | None
    prev_chunk_left_over: Tensor | None
    execution_horizon: int | None


class RealTimeChunking:
    """Policy mixin: the RTC interface LeRobot's engine checks for (`supports_rtc`, `init_rtc_processor`), over
    `config.rtc_config` and `config.chunk_size`."""

    rtc_processor: RTCProcessor | None

    def supports_rtc(self) -> bool:
        return True

    def init_rtc_processor(self) -> None:
        """(Re)build the processor from `config.rtc_config`; lerobot-rollout calls this after setting it."""
        rtc_config, chunk_size = self.config.rtc_config, self.config.chunk_size
        if rtc_config is not None and rtc_config.execution_horizon > chunk_size:
            # The engine pads the leftover to `execution_horizon`, which a shorter chunk cannot hold.
            raise ValueError(
                f"RTC `execution_horizon` ({rtc_config.execution_horizon}) exceeds the policy's `chunk_size` "
                f"({chunk_size}): set `--inference.rtc.execution_horizon` (lerobot-rollout) or "
                f"`--policy.rtc_config.execution_horizon` to at most {chunk_size}.")
        self.rtc_processor = None if rtc_config is None else RTCProcessor(rtc_config)

    def rtc_guidance(self, inference_delay: int | None = None, prev_chunk_left_over: Tensor | None = None,
                     execution_horizon: int | None = None) -> PrefixGuidance | None:
        """The guidance for one `predict_action_chunk` call, or None where RTC is off or has nothing to follow (the
        first chunk): the Euler loop then runs exactly as without RTC."""
        processor = self.rtc_processor
        if processor is None or not processor.rtc_config.enabled or prev_chunk_left_over is None:
            return None
        if inference_delay is None:
            raise ValueError("RTC needs `inference_delay` (actions executed while this chunk is inferred) with "
                             "`prev_chunk_left_over`")
        return PrefixGuidance(processor, prev_chunk_left_over, inference_delay, execution_horizon)
