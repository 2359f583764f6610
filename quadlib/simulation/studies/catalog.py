"""Studies defined by name, each in a full size and a quick size (for CI): ``python -m quadlib study <name>``.

:data:`STUDIES` maps a name to a :class:`NamedStudy`; :func:`get_study` returns its definition.  The quick
size runs the same factors on fewer levels, seeds and simulated seconds, so that the whole machinery
(cluster, store, resume) is exercised in seconds.
"""
from __future__ import annotations

from dataclasses import dataclass

from quadlib.simulation.studies import formation_kind  # noqa: F401 - registers the 'formation' run kind
from quadlib.simulation.studies.design import Levels, Range, StudyDefinition


@dataclass(frozen=True)
class NamedStudy:
    """A study in its two sizes."""

    full: StudyDefinition
    quick: StudyDefinition

    @property
    def description(self) -> str:
        return self.full.description


def _formation_grid(quick: bool) -> StudyDefinition:
    return StudyDefinition(
        name="formation-quick" if quick else "formation", run_kind="formation",
        factors={"controller": ("pd", "nmpc"), "follower_reference": ("prediction", "naive"),
                 "estimator": (True,) if quick else (False, True),
                 "gps_noise_scale": (1.0, 5.0) if quick else (1.0, 5.0, 15.0),
                 "t_final": (2.0,) if quick else (20.0,)},
        seeds=(0,) if quick else (0, 1, 2),
        description="chapter-5 'V' formation: PD vs NMPC, prediction vs naive follower references, with and "
                    "without the EKF, GPS noise from RTK-grade (x1) to metre-class (x15)")


def _formation_sensors(quick: bool) -> StudyDefinition:
    return StudyDefinition(
        name="formation-sensors-quick" if quick else "formation-sensors", run_kind="formation", design="sample",
        factors={"controller": Levels(("pd", "nmpc")), "estimator": (True,),
                 "gps_noise_scale": Range(1.0, 30.0), "ahrs_noise_scale": Range(1.0, 10.0),
                 "t_final": (2.0,) if quick else (20.0,)},
        n_samples=4 if quick else 24, sample_seed=0, seeds=(0,) if quick else (0, 1),
        description="EKF-based formation under a random sample of GPS (x1-x30) and AHRS (x1-x10) noise levels, "
                    "PD and NMPC")


#: One-factor-at-a-time sweeps of the robustness study (each from the nominal run; the defaults are the levels
#: 0 m/s, RTK x1, nominal mass and inertia, no link loss).
ROBUSTNESS_SWEEPS = {
    "wind_speed_mps": (0.0, 5.0, 10.0, 15.0, 20.0, 25.0),
    "gust_intensity_mps": (1.0, 3.0),
    "gps_noise_scale": (3.0, 10.0, 25.0, 50.0),
    "sensor": ("consumer_ahrs", "consumer"),
    "mass_scale": (0.7, 1.05),
    "inertia_scale": (0.7, 1.3),
    "link_loss_probability": (0.3, 0.9),
}


def _robustness(quick: bool) -> StudyDefinition:
    sweeps = ({"wind_speed_mps": (0.0, 6.0), "gps_noise_scale": (10.0,)} if quick else ROBUSTNESS_SWEEPS)
    return StudyDefinition(
        name="robustness-quick" if quick else "robustness", run_kind="formation",
        factors={"controller": ("pd", "nmpc"), "follower_reference": ("prediction", "naive"),
                 "estimator": (False, True), "t_final": (2.0,) if quick else (8.0,)},
        # one seed in full size too: 94 runs, half the CPU of the two-seed version (188 runs, 324 CPU-seconds),
        # so that `make reproduce` (notebook 07) stays within its budget beside the other notebooks
        sweeps=sweeps, seeds=(0,),
        description="chapter-5 'V' formation under plant disturbances, one factor at a time: wind (mean 0-25 m/s, "
                    "gusts), GPS noise (x1-x50 RTK), sensor presets, mass/inertia mismatch, leader-link loss; "
                    "PD vs NMPC, prediction vs naive references, with and without the EKF")


#: The named studies.
STUDIES = {
    "formation": NamedStudy(_formation_grid(False), _formation_grid(True)),
    "formation-sensors": NamedStudy(_formation_sensors(False), _formation_sensors(True)),
    "robustness": NamedStudy(_robustness(False), _robustness(True)),
}


def get_study(name: str, quick: bool = False) -> StudyDefinition:
    """The definition of the named study (quick or full size), or ``ValueError`` listing the names."""
    if name not in STUDIES:
        raise ValueError(f"unknown study {name!r}; defined studies: {sorted(STUDIES)}")
    return STUDIES[name].quick if quick else STUDIES[name].full
