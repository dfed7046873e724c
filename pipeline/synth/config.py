"""The knobs of the synthetic traffic (:class:`SynthConfig`), its named presets (:data:`PRESETS`)
and ``mftraj synth``'s options (:class:`SynthOptions`: a preset and what to change in it).

Shared by the simulation (:mod:`~mftraj.pipeline.synth.highway`), the raw-layout writers
(:mod:`~mftraj.pipeline.synth.writers`) and :func:`mftraj.pipeline.synth.run_synth`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import ClassVar, Literal

from ...config import DATASETS, ConfigError, canonical_name, check_fields, option

# DATASETS: the registry's order seeds each dataset's generators (see writers.recording_rng), which is
# why the registry is append-only. Argoverse 2's generator has its own seeding.


@dataclass(frozen=True)
class SynthConfig:
    """Every knob of the synthetic traffic. Lengths in m, speeds in m/s, times in s."""

    seed: int = 0
    # NGSIM: one trajectories-*.txt per recording (one Location + period in the CSV);
    # highD: one XX_* triple per recording; Argoverse: ignored (see n_scenarios).
    n_recordings: int = 1
    duration_s: float = 60.0  # recorded time per recording
    warmup_s: float = 90.0  # simulated before recording starts, so the road is already filled
    # --- geometry
    n_lanes: int = 5  # main lanes; lane 1 is the leftmost
    aux_lane: bool = True  # an auxiliary lane right of the main lanes over the whole road
    onramp_merge_end_m: float = 130.0  # on-ramp lane exists up to this x; <= 0 disables it
    offramp_start_m: float = 520.0  # off-ramp lane exists from this x on; >= road_length_m disables it
    lane_width_m: float = 3.66  # 12 ft, as on US-101 / I-80
    road_length_m: float = 640.0  # recorded section
    upstream_m: float = 120.0  # simulated road before the section (vehicles enter here)
    downstream_m: float = 120.0  # simulated road after the section (vehicles leave here)
    # --- demand
    inflow_veh_per_h: float = 6000.0  # total demand over all entry lanes (queued if the road is full)
    aux_inflow_share: float = 0.10  # share of the demand entering in the auxiliary lane
    onramp_inflow_share: float = 0.08  # share of the demand entering by the on-ramp
    exit_share: float = 0.5  # share of auxiliary-lane entrants that leave by the off-ramp
    truck_share: float = 0.05
    motorcycle_share: float = 0.005
    # --- desired speeds (normal, clipped to >= 30 % of the mean)
    car_speed_mean_mps: float = 30.0
    car_speed_std_mps: float = 3.0
    truck_speed_mean_mps: float = 24.0
    truck_speed_std_mps: float = 2.0
    # --- a speed-limited zone (x in [start, start+length]); factor 1 disables it
    bottleneck_start_m: float = 560.0
    bottleneck_length_m: float = 200.0
    bottleneck_speed_factor: float = 1.0
    # --- vehicle sizes
    car_length_mean_m: float = 4.6
    car_length_std_m: float = 0.45
    truck_length_min_m: float = 9.0
    truck_length_max_m: float = 18.0
    # --- IDM (cars; trucks get truck_accel_factor * accel and +0.3 s time gap)
    idm_time_gap_s: float = 1.2
    idm_time_gap_std_s: float = 0.2
    idm_min_gap_m: float = 2.0
    idm_accel_mps2: float = 1.2
    idm_decel_mps2: float = 2.0
    truck_accel_factor: float = 0.6
    accel_noise_mps2: float = 0.15  # std of an Ornstein-Uhlenbeck acceleration noise (drivers are not robots)
    accel_noise_tau_s: float = 1.0
    # --- MOBIL
    mobil_politeness: float = 0.3
    mobil_threshold_mps2: float = 0.2
    mobil_bsafe_mps2: float = 3.0
    mobil_right_bias_mps2: float = 0.0  # > 0 favours changes to the right (keep-right rule)
    mandatory_bonus_mps2: float = 5.0  # extra incentive of a lane change a route needs (merge, exit)
    lc_decision_interval_s: float = 1.0  # how often a driver reconsiders its lane
    lc_duration_s: float = 4.0  # lateral move from one lane centre to the next
    lc_cooldown_s: float = 4.0  # minimum time between the end of a change and the next decision
    lateral_wander_m: float = 0.15  # amplitude of the slow sway around the lane centre
    # --- dataset specific
    highd_lanes_per_direction: int = 3
    n_scenarios: int = 50  # Argoverse, Waymo Open Motion: scenarios to write
    argo_radius_m: float = 80.0  # Argoverse: OTHERS are tracked within this distance of the AV
    shard_scenarios: int = 100  # Waymo Open Motion: scenarios per TFRecord shard (the release: ~490)

    def __post_init__(self) -> None:
        if self.n_lanes < 1 or self.highd_lanes_per_direction < 1:
            raise ConfigError("need at least one lane")
        if self.duration_s <= 0 or self.road_length_m <= 0 or self.inflow_veh_per_h <= 0:
            raise ConfigError("duration_s, road_length_m and inflow_veh_per_h must be > 0")
        if self.n_recordings < 1 or self.n_scenarios < 1 or self.shard_scenarios < 1:
            raise ConfigError("n_recordings, n_scenarios and shard_scenarios must be >= 1")


PRESETS: dict[str, SynthConfig] = {
    # A short, light recording for demos and tests: the US-101 lane layout on a 300 m road that
    # fills in seconds.
    "small": SynthConfig(
        n_recordings=1, duration_s=60.0, warmup_s=40.0, n_lanes=5, road_length_m=300.0,
        upstream_m=60.0, downstream_m=60.0, onramp_merge_end_m=60.0, offramp_start_m=220.0,
        inflow_veh_per_h=6000.0, car_speed_mean_mps=16.0, truck_speed_mean_mps=13.0,
        bottleneck_start_m=260.0, bottleneck_length_m=100.0, bottleneck_speed_factor=0.6,
        n_scenarios=50,
    ),
    # Full NGSIM scale (US-101-like): ~640 m, 5 main lanes + auxiliary lane + ramps, 15-minute
    # recordings, ~2,000 vehicles each and ~150-250 in view per frame at 5-10 m/s. The congestion
    # comes from a speed-limited zone downstream (the queue it causes spills back over the section).
    "full": SynthConfig(
        n_recordings=3, duration_s=900.0, warmup_s=700.0, n_lanes=5, road_length_m=640.0,
        inflow_veh_per_h=9000.0, car_speed_mean_mps=16.0, car_speed_std_mps=2.5,
        truck_speed_mean_mps=13.0, truck_speed_std_mps=1.5,
        bottleneck_start_m=620.0, bottleneck_length_m=140.0, bottleneck_speed_factor=0.6,
        idm_time_gap_s=1.8, idm_min_gap_m=2.5, n_scenarios=200,
    ),
}  # fmt: skip
ARGOVERSE2_SCENARIOS = {"small": 200, "full": 2000}  # per preset: Argoverse 2's own generator writes these many
WAYMO_SCENARIOS = {"small": 200, "full": 2000}  # and Waymo Open Motion's


@dataclass(frozen=True)
class SynthOptions:
    """``mftraj synth``'s options: a preset and what to change in it (:meth:`config`)."""

    SECTION: ClassVar[str] = "synth"

    preset: Literal[tuple(PRESETS)] = option("small", "small or full (full NGSIM scale)")
    seed: int = option(0, "random seed")
    recordings: int | None = option(None, "recordings to write (default: the preset's)", ge=1)
    duration_s: float | None = option(None, "length of each recording (default: the preset's)", unit="s", gt=0)
    scenarios: int | None = option(None, "Argoverse, INTERACTION, Waymo Open Motion: scenarios to write (default: the preset's)", ge=1)
    layout: Literal["txt", "csv", "challenge", "recorded"] | None = option(
        None, "NGSIM: txt (original files, the default) or csv (data.transportation.gov export); INTERACTION: "
              "challenge (the prediction challenge's case files, the default) or recorded (recorded_trackfiles)")
    shard_scenarios: int | None = option(None, "Waymo Open Motion: scenarios per TFRecord shard (default 100)", ge=1)

    def __post_init__(self) -> None:
        check_fields(self)

    def config(self, dataset: str) -> SynthConfig:
        """The preset with these options applied, for ``dataset`` (a name or alias)."""
        base = PRESETS[self.preset]
        if canonical_name(dataset) == "argoverse2":
            base = dataclasses.replace(base, n_scenarios=ARGOVERSE2_SCENARIOS[self.preset])
        if canonical_name(dataset) == "waymo":
            base = dataclasses.replace(base, n_scenarios=WAYMO_SCENARIOS[self.preset])
        changes = {"n_recordings": self.recordings, "duration_s": self.duration_s, "n_scenarios": self.scenarios,
                   "shard_scenarios": self.shard_scenarios}
        return dataclasses.replace(base, seed=self.seed, **{k: v for k, v in changes.items() if v is not None})
