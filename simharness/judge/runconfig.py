"""What decides an edge-run's results: ``RunConfig`` (saved in results.json), its errors and output kind,
and the safety-filter settings a run derives from its flags (edge-run and edge-sweep share them)."""
from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass, field
from pathlib import Path

from edgebc.runtime.errors import EdgeBCError
from edgebc.runtime.outputs import OutputKind

from ..world.dynamics import assured_brake
from ..world.scooter import scooter_preset
from ..world.sensors import RANGE_SENSOR_PRESETS

RESULTS_FORMAT = "edgebc.closed_loop_results"
#: How ``edge-run --out`` recognises an earlier results folder it may replace.
RESULTS_OUTPUT = OutputKind("results folder", "results.json", RESULTS_FORMAT)


class EvalError(EdgeBCError):
    """edge-run was asked for something it cannot do (bad options, an unusable suite or bundle)."""


@dataclass(frozen=True)
class RunConfig:
    """Everything that decides an edge-run's results; saved in results.json so a run can be rebuilt."""

    bundle: str | None = None
    expert: bool = False
    #: What the expert's yielding rule reads: ``truth`` (every actor's true state) or ``tracks`` (the perceived
    #: tracks: what a policy could reach with the scooter's perception, its upper bound).
    expert_sees: str = "truth"
    control_hz: float = 10.0
    latency_ms: float = 0.0  # fixed delay before each action takes effect
    latency_source: str = "none"  # median-measured | fixed | profile:NAME | measured-per-frame | none
    per_frame_latency: bool = False  # use each frame's measured Decision.latency_ms instead
    threads: int = 1  # onnxruntime intra-op threads per worker
    max_time_s: float | None = None  # None: the env's timeout scaled to the route length
    plots: bool = True
    video: bool = False
    suite: str = ""
    # The expert's view only: a bundle is always driven on the image spec in its own manifest.
    image_spec: dict = field(default_factory=dict)
    trusted_keys: list[str] | None = None  # public keys whose signed bundles may run native code; None: the env's
    allow_native: bool = False
    bundle_provenance: dict = field(default_factory=dict)  # signed, signer, trusted, engine of the loaded bundle
    #: The execution providers asked for (an ExecutionConfig as a dict; empty: CPU); those used are in
    #: bundle_provenance["providers"].
    execution: dict = field(default_factory=dict)
    noise: str = "none"  # localization preset name or file
    noise_model: dict = field(default_factory=dict)  # its LocalizationSpec fields; {} = the true pose
    #: The scooter (world.scooter.SCOOTER_PRESETS) and its ScooterSpec fields. A results file without
    #: ``scooter`` predates the presets: it was driven on the 6 m/s^2 step-brake scooter, today's ``sport``.
    scooter: str = "rider"
    scooter_model: dict = field(default_factory=dict)
    dynamics: str = "nominal"  # dynamics preset name or file
    dynamics_model: dict = field(default_factory=dict)  # its DynamicsSpec fields; {} = nominal
    latency_from: str | None = None  # an edge-profile report whose raw samples are replayed per frame
    latency_replay: dict = field(default_factory=dict)  # what that replay holds (n, scale, p50, p99, max)
    safety_filter: dict = field(default_factory=dict)  # SafetyFilterConfig fields; {} = no filter, no range sensors
    safety_filter_source: str = ""  # the file, "bundle manifest" or "defaults for this loop"
    range_sensors: dict = field(default_factory=dict)  # the RangeSensorSpec the filter reads
    #: ``edgebc.runtime.stop_hold.StopHold`` settings (hold_s, creep_speed_mps, lead_s[, standoff_s, sure_stop]);
    #: {} = the policy's stops as said
    stop_hold: dict = field(default_factory=dict)
    stop_hold_source: str = ""  # "--stop-hold", "bundle manifest" or "defaults"
    rerun: str | None = None  # --rerun: the .rrd file every episode's steps are logged into (judge/rerunlog.py)

    def to_dict(self) -> dict:
        return asdict(self)



def _safety_filter(a, file_cfg, policy, control_hz: float, latency_ms: float) -> tuple[dict, str, dict]:
    """(filter config, where it came from, range sensor spec) for ``--safety-filter``; ({}, "", {}) without it."""
    if a.safety_filter is None:
        return {}, "", {}
    from edgebc.runtime.safety import SafetyFilterConfig

    if file_cfg is not None:
        cfg, source = file_cfg, str(Path(a.safety_filter).resolve())
    elif policy is not None and policy.bundle.manifest.safety_filter is not None:
        cfg, source = policy.bundle.manifest.safety_filter, "bundle manifest"
    else:  # the brake starts one control period plus the inference latency after a reading
        decel, jerk = assured_brake(scooter_preset(getattr(a, "scooter", "rider")))
        cfg = SafetyFilterConfig(latency_s=round(1.0 / control_hz + latency_ms / 1000.0, 4),
                                 sensor_range_m=RANGE_SENSOR_PRESETS[a.range_sensors or "ultrasonic"].max_m,
                                 decel_mps2=decel, jerk_mps3=jerk, control_period_s=round(1.0 / control_hz, 4))
        source = "defaults for this loop"
    sensors = dataclasses.replace(RANGE_SENSOR_PRESETS[a.range_sensors or "ultrasonic"], angles_deg=cfg.beam_angles_deg)
    return cfg.to_dict() | {"beam_angles_deg": list(cfg.beam_angles_deg)}, source, sensors.to_dict()


def safety_for_loop(policy, control_hz: float, latency_ms: float) -> dict:
    """The RunConfig fields of the safety filter ``edge-run --safety-filter`` (no FILE) would run for this policy
    at this rate and latency: the bundle manifest's filter, else the defaults for this loop."""
    from types import SimpleNamespace

    config, source, sensors = _safety_filter(SimpleNamespace(safety_filter="", range_sensors=None), None, policy,
                                             float(control_hz), float(latency_ms))
    return {"safety_filter": config, "safety_filter_source": source, "range_sensors": sensors}


def stop_hold_for(policy) -> dict:
    """The RunConfig fields of the hold ``edge-run --stop-hold`` (no H) runs for this policy: its bundle manifest's
    ``stop_hold`` section, else the defaults (an expert, ``policy`` None, has no manifest)."""
    from edgebc.runtime.stop_hold import LEAD_S, StopHoldConfig

    section = policy.bundle.manifest.stop_hold if policy is not None else None
    if section is None:
        return {"stop_hold": StopHoldConfig(lead_s=LEAD_S).settings(), "stop_hold_source": "defaults"}
    return {"stop_hold": section.settings(), "stop_hold_source": "bundle manifest"}
