"""Processor-step names that 0.1.0 saved. LeRobot restores a saved pipeline by each step's registry name, and
pi05_jepa's split of frames t and t+δ was registered as `pi05_jepa_split_future_frame` before jepa_wam shared it
(`policies/processor_steps.SplitFutureFramesStep`). A 0.1.0 pi05_jepa processor saved again keeps the old name.
Can go in 0.2.0, whose checkpoints' processors name the shared step."""

from dataclasses import dataclass

from lerobot.processor import ProcessorStepRegistry

from lerobot_policy_jepawam.policies.processor_steps import SplitFutureFramesStep


@ProcessorStepRegistry.register(name="pi05_jepa_split_future_frame")
@dataclass
class Pi05JepaSplitFutureFrameStep(SplitFutureFramesStep):
    """`SplitFutureFramesStep` under its 0.1.0 name."""
