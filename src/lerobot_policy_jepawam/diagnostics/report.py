"""`diagnostics.md`: each analysis' table laid out as the paper's, the paper's numbers beside the measured ones.

The paper's numbers are its appendix tables on RoboTwin Clean-20 (external camera, ViT-L V-JEPA 2.1 at 384 px),
where one gap step is 10 frames at 25 fps and δ = 50 frames. The section "The policy's own prediction"
(`--policy.path`) has no counterpart in the paper.
"""

from lerobot_policy_jepawam.diagnostics.sampling import PAPER_FPS, PAPER_GAP_FRAMES, UNSEEN_GAPS
from lerobot_policy_jepawam.diagnostics.spatial import CONTROLS

PAPER = {
    "gap": {"future": (16.7, (16.7, 16.7)), "current": (44.6, (42.5, 47.0)), "endpoint_diff": (47.0, (45.0, 49.1)),
            "joint": (67.2, (65.3, 69.1)), "joint_minus_endpoint_diff": (20.1, (18.3, 21.9))},
    "unseen_gap": {"endpoint_diff": {1: 8.09, 3: 10.93, 5: 20.95, "interpolation": 9.51, "overall": 13.32},
                   "joint": {1: 10.22, 3: 4.39, 5: 12.03, "interpolation": 7.31, "overall": 8.88},
                   "endpoint_diff_minus_joint": (4.44, (3.87, 5.00))},
    "residual": {"endpoint_diff": 0.485, "joint": 0.582, "joint_minus_endpoint_diff": (0.097, (0.082, 0.112)),
                 "steps": 49, "per_step_range": (0.069, 0.116)},
    "displacement": {"endpoint_diff": (0.740, (0.711, 0.777)), "joint": (0.718, (0.680, 0.761)),
                     "joint_minus_endpoint_diff": (-0.022, (-0.036, -0.009))},
    "spatial": {"static_current": 0.279, "static_future": 0.182, "static_endpoint_mean": 0.190},
}
NAMES = {"future": "Future only", "current": "Current only", "endpoint_diff": "Endpoint difference",
         "joint": "Joint target"}
SPATIAL_NAMES = {"static_current": "Joint vs. matched static current",
                 "static_future": "Joint vs. matched static future",
                 "static_endpoint_mean": "Joint vs. matched static endpoint mean"}


def _ci(ci, digits: int) -> str:
    return "–" if ci[0] is None else f"{ci[0]:.{digits}f}, {ci[1]:.{digits}f}"


def _with_ci(estimate: dict, digits: int, signed: bool = False) -> str:
    sign = "+" if signed else ""
    return f"{estimate['value']:{sign}.{digits}f} [{_ci(estimate['ci'], digits)}]"


def _header(s: dict) -> list[str]:
    step, fps, counts = s["gap_step_frames"], s["fps"], s["samples"]
    left_out = "; ".join(f"{n} {why}" for why, n in s["left_out"].items()) or "none"
    return [
        "# JEPA-WAM target diagnostics",
        "",
        f"Dataset `{s['dataset']}`, camera `{s['camera']}`, {fps} fps. Encoder `{s['encoder']['preset']}` from "
        f"`{s['encoder']['checkpoint']}` (weights sha256 `{s['encoder']['sha256'][:12]}`).",
        f"One gap step is {step} frames ({step / fps:.3g} s; the paper's {PAPER_GAP_FRAMES} frames at {PAPER_FPS} fps "
        f"are {PAPER_GAP_FRAMES / PAPER_FPS:.3g} s) and δ = {5 * step} frames ({5 * step / fps:.3g} s; the paper's "
        f"{5 * PAPER_GAP_FRAMES}). Pool: {s['pool']}. Ridge strength chosen on the validation episodes; 95 % "
        f"intervals from {s['resamples']:,} paired episode-level bootstrap resamples of the test episodes; seed "
        f"{s['seed']}.",
        f"Episodes of {counts['tasks']} tasks, train / validation / test: {counts['train']} / {counts['validation']} / "
        f"{counts['test']}; {counts['gap_pairs']} gap pairs, {counts['transitions']} transitions. Left out: "
        f"{left_out}.",
    ]


def _gap(r: dict) -> list[str]:
    paper = PAPER["gap"]
    gaps = ", ".join(map(str, r["gaps_frames"]))
    lines = ["## (a) Gap decoding with the future frame fixed", "",
             f"Six gaps of {gaps} frames, the future frame the same for all six; {r['test_pairs']} test pairs; "
             "chance 16.7 %. Confusion matrices (rows: true gap, columns: predicted): `gap_confusion.png`.", "",
             "| Representation | Accuracy (%) ↑ | 95 % CI | Paper | Paper 95 % CI |", "|---|---|---|---|---|"]
    for name, label in NAMES.items():
        value, ci = paper[name]
        lines.append(f"| {label} | {r[name]['value']:.1f} | {_ci(r[name]['ci'], 1)} | {value:.1f} | {_ci(ci, 1)} |")
    value, ci = paper["joint_minus_endpoint_diff"]
    lines += ["", f"Joint − endpoint difference: {_with_ci(r['joint_minus_endpoint_diff'], 1, True)} points "
                  f"(paper {value:+.1f} [{_ci(ci, 1)}])."]
    return lines


def _paper_frames(step: int) -> str:
    if step == PAPER_GAP_FRAMES:
        return "A gap step is as many frames as the paper's, so the errors compare frame for frame."
    return (f"The paper's errors are in its frames, where a gap step is {PAPER_GAP_FRAMES} frames (here {step}): "
            f"multiply ours by {PAPER_GAP_FRAMES / step:.3g} to compare them in gap steps.")


def _unseen_gap(r: dict, step: int) -> list[str]:
    paper = PAPER["unseen_gap"]
    train = ", ".join(map(str, r["train_gaps_frames"]))
    lines = ["## (b) Unseen temporal gaps", "",
             f"Gap regression trained on gaps of {train} frames, tested on the others; mean absolute error in frames, "
             f"lower is better. {_paper_frames(step)}", "",
             "| Test gap (frames) | Endpoint difference | Joint target | Paper: endpoint difference | Paper: joint |",
             "|---|---|---|---|---|"]
    rows = [(str(k * step), f"{k * step} (paper {k * PAPER_GAP_FRAMES})", k) for k in UNSEEN_GAPS]
    rows += [("interpolation", f"interpolation ({UNSEEN_GAPS[0] * step}, {UNSEEN_GAPS[1] * step})", "interpolation"),
             ("overall", "overall", "overall")]
    for key, label, paper_key in rows:
        lines.append(f"| {label} | {_with_ci(r['endpoint_diff'][key], 2)} | {_with_ci(r['joint'][key], 2)} | "
                     f"{paper['endpoint_diff'][paper_key]:.2f} | {paper['joint'][paper_key]:.2f} |")
    value, ci = paper["endpoint_diff_minus_joint"]
    lines += ["", f"Endpoint difference − joint, overall: {_with_ci(r['endpoint_diff_minus_joint'], 2, True)} frames "
                  f"(paper {value:+.2f} [{_ci(ci, 2)}], its frames)."]
    return lines


def _residual(r: dict) -> list[str]:
    paper, difference = PAPER["residual"], r["joint_minus_endpoint_diff"]
    value, ci = paper["joint_minus_endpoint_diff"]
    lo, hi = difference["per_step_range"]
    return ["## (c) Trajectory residual beyond the endpoint displacement", "",
            f"The robot state at each of the {r['steps']} steps between t and t+δ, less the straight line from s_t to "
            f"s_t+δ ({r['steps']} × {r['state_dims']} targets); R² per step is the mean over state dimensions, the "
            "table its mean over steps. Higher is better.", "",
            "| Target | Endpoint diff. | Joint target | Joint − endpoint diff. | Paper: endpoint diff. | "
            "Paper: joint | Paper: difference |", "|---|---|---|---|---|---|---|",
            f"| {r['state_dims']}-D state residual | {_with_ci(r['endpoint_diff'], 3)} | {_with_ci(r['joint'], 3)} | "
            f"{_with_ci(difference, 3, True)} | {paper['endpoint_diff']:.3f} | {paper['joint']:.3f} | {value:+.3f} "
            f"[{_ci(ci, 3)}] |", "",
            f"The joint target is better at {difference['steps_joint_better']} of {r['steps']} steps, by {lo:+.3f} to "
            f"{hi:+.3f} (paper: all {paper['steps']}, by +{paper['per_step_range'][0]} to "
            f"+{paper['per_step_range'][1]}; its 14-D state, 12-D arm 0.488 → 0.581)."]


def _displacement(r: dict) -> list[str]:
    paper = PAPER["displacement"]
    lines = ["## (d) Endpoint displacement", "", f"s_t+δ − s_t ({r['state_dims']}-D), mean R² over dimensions.", "",
             "| Representation | Mean R² ↑ | 95 % CI | Paper | Paper 95 % CI |", "|---|---|---|---|---|"]
    for name in ("endpoint_diff", "joint"):
        value, ci = paper[name]
        lines.append(f"| {NAMES[name]} | {r[name]['value']:.3f} | {_ci(r[name]['ci'], 3)} | {value:.3f} | "
                     f"{_ci(ci, 3)} |")
    value, ci = paper["joint_minus_endpoint_diff"]
    lines += ["", f"Joint − endpoint difference: {_with_ci(r['joint_minus_endpoint_diff'], 3, True)} "
                  f"(paper {value:+.3f} [{_ci(ci, 3)}])."]
    return lines


def _spatial(r: dict) -> list[str]:
    lines = ["## (e) Spatial diagnostic of the joint target", "",
             f"{r['transitions']} held-out transitions of {r['episodes']} test episodes; median over transitions of "
             "the patch-wise Pearson correlation of r_p = 1 − cos(Y_joint,p, Y_control,p) with |RGB change| on the "
             "patch grid. Frames, RGB change and r_p of a few: `spatial.png`.", "",
             "| Spatial comparison | Median correlation | 95 % CI | Flat maps left out | Paper |",
             "|---|---|---|---|---|"]
    for name in CONTROLS:
        median = "–" if r[name]["median"] is None else f"{r[name]['median']:.3f}"
        lines.append(f"| {SPATIAL_NAMES[name]} | {median} | {_ci(r[name]['ci'], 3)} | {r[name]['constant_maps']} | "
                     f"{PAPER['spatial'][name]:.3f} |")
    return lines


COSINE_NAMES = {"prediction": "The policy's prediction Ŷ", "copy_present": "Copy the present: Y of (O_t, O_t)",
                "training_mean": "Training mean of Y (ignores the scene)",
                "static_future": "Static future: Y of (O_t+δ, O_t+δ) (sees O_t+δ)"}
PROBED_NAMES = {"current": "Current only, Pool(Z_t)", "prediction": "The policy's prediction, Pool(Ŷ)",
                "joint": "Joint target, Pool(Y) (frozen)"}


def _seen(s: dict) -> str:
    data = s["training_data"]
    if data["dataset"] == "other":
        root = f"`{data['trained_root']}`" if data["trained_root"] else "LeRobot's cache"
        return (f"The policy was trained on `{data['trained_repo_id']}` at {root}, not on this dataset: Ŷ is out of "
                "sample for it, unless these episodes repeat its training ones.")
    if data["dataset"] == "unknown":
        return ("The checkpoint has no train_config.json: whether the policy saw these episodes is unknown; on its "
                "training dataset every Ŷ here is in sample for it.")
    train, validation, test = data["trained_episodes_by_split"]
    where = (f"on {train} / {validation} / {test} of the probes' train / validation / test episodes, so its Ŷ is in "
             "sample for it there")
    if test:
        return (f"**In sample**: the policy was trained on this dataset, {where}, the test split's included: neither "
                "the cosine nor the probes are out of sample for the policy. Diagnose it on episodes it never saw, "
                "e.g. demonstrations recorded at another seed.")
    return f"The policy was trained on this dataset, {where}; the test episodes it never saw."


def _prediction_header(r: dict) -> list[str]:
    s = r["settings"]
    delta = f"δ = {s['delta_frames']} frames, the policy's own"
    if s["delta_frames"] != s["future_offset"]:
        delta = (f"δ = {s['delta_frames']} frames, **not the δ = {s['future_offset']} its head was trained to "
                 "predict**: where the fps allows, choose --gap_seconds to make five gap steps its δ")
    cameras = ", ".join(f"`{k}`" for k in s["camera_keys"])
    return ["## The policy's own prediction", "",
            f"Checkpoint `{s['path']}` (weights sha256 `{s['sha256'][:12]}`), target `{s['transition_target']}`, "
            f"alignment `{s['alignment']}`, computing in {s['compute_dtype']}. Ŷ = G_φ(hidden states at the visual "
            "positions), computed as training computes it (deployment never does), on the design's transitions "
            f"(O_t, O_t+δ; {delta}), the instruction and state of frame t through the policy's saved preprocessor; "
            f"camera `{s['camera']}` of its {cameras}.", "", _seen(s)]


def _cosine(r: dict) -> list[str]:
    cosine = r["cosine"]
    lines = [f"### Cosine to the target, {r['test_transitions']} test transitions", "",
             "Patch-wise cos(·, Y), the mean over patches and transitions (the loss is 1 − it); the references on the "
             "same transitions.", "", "| Prediction of Y | cos ↑ | 95 % CI |", "|---|---|---|"]
    lines += [f"| {label} | {cosine[name]['value']:.3f} | {_ci(cosine[name]['ci'], 3)} |"
              for name, label in COSINE_NAMES.items()]
    lines += ["", f"Ŷ − copy the present: {_with_ci(cosine['prediction_minus_copy_present'], 3, True)}; Ŷ − training "
                  f"mean: {_with_ci(cosine['prediction_minus_training_mean'], 3, True)}. How close Ŷ is to copying the "
                  f"present, cos(Ŷ, Y of (O_t, O_t)): {_with_ci(cosine['prediction_to_copy_present'], 3)}."]
    if r["settings"]["alignment"] == "irepa":
        lines += ["", "iREPA: Y is normalised over each view's patches, as its loss compares them, so its patch mean "
                      "is zero and the pooled probes below read little by construction."]
    return lines


def _anticipation(r: dict) -> list[str]:
    residual, displacement = r["residual"], r["displacement"]
    ahead = residual["prediction_minus_current"]
    lines = ["### What a probe reads of the transition", "",
             "Probes (c) and (d) on the design's splits, ridge chosen on the validation episodes: the "
             f"{residual['steps']} intermediate states less the straight line, and s_t+δ − s_t. Pool(Ŷ) holds only "
             "what O_t and the "
             "instruction imply: above Pool(Z_t), the policy anticipates; level with it, Ŷ holds no more of the "
             "transition than the present frame.", "",
             "| Representation | (c) residual, mean R² ↑ | 95 % CI | (d) displacement, mean R² ↑ | 95 % CI |",
             "|---|---|---|---|---|"]
    lines += [f"| {label} | {residual[name]['value']:.3f} | {_ci(residual[name]['ci'], 3)} | "
              f"{displacement[name]['value']:.3f} | {_ci(displacement[name]['ci'], 3)} |"
              for name, label in PROBED_NAMES.items()]
    lines += ["", f"Ŷ − Z_t: residual {_with_ci(ahead, 3, True)}, Ŷ better at {ahead['steps_prediction_better']} of "
                  f"{residual['steps']} steps; displacement "
                  f"{_with_ci(displacement['prediction_minus_current'], 3, True)}. Joint target − Ŷ: residual "
                  f"{_with_ci(residual['joint_minus_prediction'], 3, True)}, displacement "
                  f"{_with_ci(displacement['joint_minus_prediction'], 3, True)}.", "",
              "| Step k, residual R² | " + " | ".join(PROBED_NAMES.values()) + " |", "|---|---|---|---|"]
    for k, values in enumerate(zip(*(residual[name]["per_step"] for name in PROBED_NAMES), strict=True), 1):
        lines.append(f"| {k} | " + " | ".join("–" if v is None else f"{v:.3f}" for v in values) + " |")
    return lines


def _prediction(r: dict) -> list[str]:
    return [*_prediction_header(r), "", *_cosine(r), "", *_anticipation(r)]


def markdown(results: dict) -> str:
    """The report of `results` (`probes.analyse`'s, with its "settings"), the paper's numbers beside each."""
    settings = results["settings"]
    sections = {"gap": _gap, "unseen_gap": lambda r: _unseen_gap(r, settings["gap_step_frames"]),
                "residual": _residual, "displacement": _displacement, "spatial": _spatial}
    lines = _header(settings)
    for probe, section in sections.items():
        if probe in results:
            lines += ["", *section(results[probe])]
    if "prediction" in results:
        lines += ["", *_prediction(results["prediction"])]
    return "\n".join(lines) + "\n"
