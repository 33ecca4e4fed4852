"""Processor steps of the authors' released LIBERO policy, which `jepawam-import` puts into its pipelines.

The gripper. Their training target for the gripper is `1 - clip(a, 0, 1)` (1 = open) and is left out of the q01/q99
normalisation (`mask`); their evaluator turns the predicted value into LIBERO's command with
`normalize_gripper_action(binarize=True)` then `invert_gripper_action`, i.e. `-sign(2g - 1)` (-1 = open,
+1 = close). LeRobot's LIBERO env applies nothing of the kind, so the step goes right after the un-normaliser of the
imported policy's postprocessor.

The suite. The release holds statistics per LIBERO suite, and an import keeps one (`unnorm_key`); their evaluator
picks `{suite}_no_noops` itself, while `lerobot-eval --env.task=<suite>` cannot tell the policy which suite it runs.
So the preprocessor of an import for a LIBERO suite looks each new instruction up in LIBERO's task lists and warns,
once, at the first that is a task of another suite. A warning, not an error: an instruction does not prove the env's
suite (LIBERO-90 shares some with the others), and evaluating one suite with another's statistics is a legitimate
experiment, only never a silent one.
"""

import logging
from dataclasses import dataclass, field
from typing import Any

import torch
from lerobot.processor import ActionProcessorStep, ComplementaryDataProcessorStep, ProcessorStepRegistry

from lerobot_policy_jepawam.policies.processor_steps import KeepsFeatures

logger = logging.getLogger(__name__)

# The suites of LIBERO's benchmark whose statistics the release names `<suite>_no_noops`, and LIBERO-90, which it was
# trained on too. Their variants (LIBERO-Plus, LIBERO-Pro) reuse these instructions or perturb them.
LIBERO_SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90")
STATISTICS_SUFFIX = "_no_noops"


@ProcessorStepRegistry.register(name="jepa_wam_release_gripper")
@dataclass
class ReleaseGripperStep(KeepsFeatures, ActionProcessorStep):
    """Last action dim: predicted open-ness g in [0, 1] -> LIBERO gripper command -sign(2g - 1).
    Exactly g = 0.5 gives 0, as `np.sign` does in the authors' evaluator."""

    def action(self, action: torch.Tensor) -> torch.Tensor:
        action = action.clone()
        action[..., -1] = -torch.sign(2 * action[..., -1] - 1)
        return action


def statistics_suite(unnorm_key: str | None) -> str | None:
    """The LIBERO suite whose statistics `unnorm_key` names, None for any other key."""
    suite = (unnorm_key or "").removesuffix(STATISTICS_SUFFIX)
    return suite if suite in LIBERO_SUITES else None


def instruction_suites(instruction: str) -> list[str]:
    """The LIBERO suites with a task of this instruction; none where LIBERO is not installed (not evaluating on it)."""
    try:
        from libero.libero.benchmark import task_maps
    except ImportError:
        return []
    return [s for s in LIBERO_SUITES if any(t.language == instruction for t in task_maps.get(s, {}).values())]


@ProcessorStepRegistry.register(name="jepa_wam_release_suite_check")
@dataclass
class ReleaseSuiteCheckStep(KeepsFeatures, ComplementaryDataProcessorStep):
    """One warning, at the first instruction that is a task of LIBERO suites other than `unnorm_key`'s."""

    unnorm_key: str
    _seen: set[str] = field(default_factory=set, init=False, repr=False)
    _warned: bool = field(default=False, init=False, repr=False)

    def complementary_data(self, complementary_data: dict[str, Any]) -> dict[str, Any]:
        task = complementary_data.get("task") or []
        suite = statistics_suite(self.unnorm_key)
        for instruction in ({task} if isinstance(task, str) else set(task)) - self._seen:
            self._seen.add(instruction)
            found = instruction_suites(instruction)
            if found and suite not in found and not self._warned:
                self._warned = True
                logger.warning(
                    "This policy un-normalises its actions with the statistics of %s (`unnorm_key` %s), but the "
                    "task %r is from %s: its actions are scaled for another suite. For %s, import the release again "
                    "with `--unnorm_key=%s%s`.", suite, self.unnorm_key, instruction, " and ".join(found), found[0],
                    found[0], STATISTICS_SUFFIX)
        return complementary_data

    def get_config(self) -> dict[str, Any]:
        return {"unnorm_key": self.unnorm_key}
