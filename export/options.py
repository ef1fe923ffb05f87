"""The export options every kind of bundle takes: one typed object, read once from edge-export's arguments."""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any, Callable

from .errors import ExportError

#: Keyword arguments shared by ``export_bundle`` and the bring-your-own exports, named as edge-export's flags.
SHARED_OPTIONS = ("int8", "calib", "calib_method", "calib_size", "parity", "parity_size", "min_agreement", "name")


@dataclass(frozen=True)
class ExportOptions:
    """How a bundle is made, whatever the model: precision and calibration, the parity set and threshold, the
    bundle's name, the signing key, whether tree heads are compiled, and who hears about each stage."""

    int8: bool = False
    calib: Any = None  # a dataset folder (or labels CSV) of calibration frames
    calib_method: str = "minmax"
    calib_size: int = 300
    parity: Any = None  # a dataset of held-out frames (default: the run's split, the calibration set or probes)
    parity_size: int = 1000
    min_agreement: float = 0.99
    name: str | None = None
    sign_key: Any = None  # an Ed25519 private-key file, or a loaded key
    compile_trees: bool = True
    #: The manifest's ``stop_hold`` section ({"hold_s", "creep_speed_mps"[, "standoff_s", "sure_stop"]
    #: [, "lead_s"]}, from ``--stop-hold``); None: none.
    stop_hold: dict | None = None
    on_step: Callable[[str], None] | None = None

    def step(self, label: str) -> None:
        """Tell ``on_step`` that the stage ``label`` starts."""
        if self.on_step is not None:
            self.on_step(label)

    def kwargs(self) -> dict:
        """These options as the keyword arguments of ``export_bundle``."""
        return asdict(self)

    @classmethod
    def from_kwargs(cls, options: "ExportOptions | None", kwargs: dict) -> "ExportOptions":
        """``options``, or one built from the same keywords passed loose (the older calling convention)."""
        if options is not None and kwargs:
            raise TypeError(f"give either options= or keyword options, not both ({', '.join(kwargs)})")
        if options is not None:
            return options
        unknown = set(kwargs) - {f.name for f in fields(cls)}
        if unknown:
            raise TypeError(f"unknown export option {sorted(unknown)[0]!r}")
        return cls(**kwargs)


def options_from_args(args, on_step=None) -> ExportOptions:
    """The export options edge-export's parsed arguments ask for (``--sign`` becomes ``sign_key``, ``--stop-hold``
    and ``--stop-hold-speed`` the checked ``stop_hold`` section)."""
    return ExportOptions(**{k: getattr(args, k) for k in SHARED_OPTIONS}, sign_key=args.sign,
                         compile_trees=not args.no_compile, stop_hold=stop_hold_from_args(args), on_step=on_step)


def stop_hold_from_args(args) -> dict | None:
    """The manifest's ``stop_hold`` section from ``--stop-hold [H]`` and ``--stop-hold-speed V``, checked; None
    without ``--stop-hold``. A bad value is an ExportError naming it."""
    from edgebc.runtime.stop_hold_config import (
        CREEP_SPEED_MPS,
        LEAD_NEEDS_HOLD,
        LEAD_S,
        SPEED_NEEDS_HOLD,
        STANDOFF_NEEDS_HOLD,
        SURE_STOP,
        StopHoldError,
        check_lead,
        check_settings,
        check_standoff,
    )

    hold, speed = getattr(args, "stop_hold", None), getattr(args, "stop_hold_speed", None)
    standoff, lead = getattr(args, "stop_hold_standoff", None), getattr(args, "stop_hold_lead", None)
    if hold is None:
        if speed is not None or standoff is not None or lead is not None:
            raise ExportError(SPEED_NEEDS_HOLD if speed is not None else
                              STANDOFF_NEEDS_HOLD if standoff is not None else LEAD_NEEDS_HOLD)
        return None
    try:
        hold_s, creep = check_settings(hold, CREEP_SPEED_MPS if speed is None else speed)
        section = {"hold_s": hold_s, "creep_speed_mps": creep}
        if standoff is not None:
            section |= dict(zip(("standoff_s", "sure_stop"), check_standoff(standoff, SURE_STOP)))
        section["lead_s"] = check_lead(LEAD_S if lead is None else lead)
    except StopHoldError as e:
        raise ExportError(str(e)) from None
    return section


def shared_options(args) -> dict:
    """The shared keyword arguments from parsed edge-export arguments (``--sign`` becomes ``sign_key``)."""
    return {k: getattr(args, k) for k in SHARED_OPTIONS} | {"sign_key": args.sign}
