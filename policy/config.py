"""Dataclass configs for SGP, the SGD model, augmentation and training.

A `PolicyConfig` is everything needed to rebuild a trained policy: it is written to a
checkpoint's `config.json` and read back with a format version check. Presets
(`sgdapp.policy.presets`) are only different values of these fields, never code paths.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any, Literal

FORMAT_VERSION = 1
"""Bumped whenever a checkpoint written by this code could not be rebuilt by older code."""

Frame = Literal["gripper", "gripper-yaw", "base"]
HistoryFrame = Literal["own", "current"]
Sampling = Literal["category", "uniform"]
RobotLabel = Literal["background", "category", "drop"]


class ConfigError(ValueError):
    """A config value is out of range, unknown or from an incompatible version."""


@dataclass
class SGPConfig:
    """How one RGB-D observation becomes the policy's point cloud (Semantic Guided Perception)."""

    frame: Frame = "gripper"
    """`gripper`: points minus the gripper position, base axes (the paper); `gripper-yaw`: also
    rotated into the gripper's yaw; `base`: the robot base frame (DP3)."""
    sampling: Sampling = "category"
    """`category`: equal share per present label, remainder to background; `uniform`: FPS (DP3)."""
    n_points: int = 1024
    fps_within_category: bool = False
    """Farthest-point sampling inside each category instead of random choice."""
    n_objects: int = 1
    """Object labels 1..n_objects; the label feature is one-hot over 0..n_objects."""
    robot_label: int = 255
    robot_mode: RobotLabel = "background"
    """What the sim's oracle robot label becomes. `background` matches the click-mask path,
    which only has 0..N, so a policy trained on oracle labels deploys on clicked masks."""
    background_labels: tuple[int, ...] = ()
    """Object labels that join the background: a masked or rendered body whose position never
    changes (a fixed wall) tells the policy nothing about where to go, yet with category sampling
    it takes an object's share of the points and can become the landmark the policy steers by."""
    crop_min: tuple[float, float, float] = (-1.0, -1.0, -1.0)
    crop_max: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """Workspace box in the reference frame (metres); points outside are dropped."""
    pixel_stride: int = 2
    """Use every k-th background pixel in both directions (objects keep all of theirs with
    category sampling): a 240x320 frame has ~77k points for 512-1024 samples, and thinning
    the background first makes SGP ~3x cheaper without starving any category."""
    min_depth: float = 0.05
    max_depth: float = 3.0
    """Depth readings outside this range (including 0 = no reading) are dropped."""
    remember_occluded: bool = False
    """Object permanence (`policy.occlusion`): an object category with fewer than `hidden_below`
    points in a frame is replaced by its points from the last frame it was visible in, moved
    with the TCP if it was then within `carry_radius` of it. Stateful over an episode, in training
    (each demo in order) and in `Policy.act` alike."""
    hidden_below: int = 10
    carry_radius: float = 0.1

    @property
    def n_categories(self) -> int:
        return self.n_objects + 1 + (1 if self.robot_mode == "category" else 0)

    def validate(self) -> None:
        _check(self.frame in ("gripper", "gripper-yaw", "base"), f"unknown frame {self.frame!r}")
        _check(self.sampling in ("category", "uniform"), f"unknown sampling {self.sampling!r}")
        _check(self.robot_mode in ("background", "category", "drop"), f"bad robot_mode {self.robot_mode!r}")
        _check(self.n_points >= 8, "n_points must be at least 8")
        _check(self.n_objects >= 0, "n_objects must be >= 0")
        _check(self.robot_label > self.n_objects, "robot_label must be above the object labels")
        _check(len(self.crop_min) == 3 and len(self.crop_max) == 3, "crop boxes are 3-D")
        _check(all(a < b for a, b in zip(self.crop_min, self.crop_max, strict=True)), "crop_min < crop_max")
        _check(0 <= self.min_depth < self.max_depth, "0 <= min_depth < max_depth")
        _check(self.pixel_stride >= 1, "pixel_stride must be >= 1")
        _check(self.hidden_below >= 1, "hidden_below must be at least 1")
        _check(self.carry_radius >= 0, "carry_radius must be >= 0")
        _check(all(1 <= b < self.robot_label for b in self.background_labels),
               f"background_labels must be object labels (1..{self.robot_label - 1})")


MEMORY_FIELDS = ("remember_occluded", "hidden_below", "carry_radius")
"""`SGPConfig`'s occlusion-memory fields: settable after training, and left out of the cloud
cache key while the memory is off."""


@dataclass
class ModelConfig:
    """Sizes of the SGD network: point encoder, h MLP and the FiLM temporal U-Net."""

    encoder_dims: tuple[int, ...] = (64, 128, 256)
    encoder_out: int = 64
    encoder_layernorm: bool = True
    point_scale: float = 10.0
    """Points (metres, reference frame) are multiplied by this before the point encoder. The object
    a gripper-centred policy grasps lies a few cm from the origin, where the first layer's x, y, z
    terms are a few percent of its label embedding's; at 1 the encoder barely resolves a cm.
    Checkpoints written before the field existed load at 1 (metres), as they were trained."""
    point_radius: float = 0.1
    """0: `point_scale` is one gain everywhere. R > 0 (metres): the gain falls off with distance r
    from the gripper as 1 / (1 + r / R), so the grasp is seen at `point_scale` while a start far
    outside the demos' region enters no farther than `point_scale` x R (`PointEncoder.scaled`).
    The default 0.1 m was adopted by rule 4 (benchmarks/results/rules/point_radius_rule4.txt);
    checkpoints written before the field existed load at 0, as they were trained."""
    h_dims: tuple[int, ...] = (64, 64)
    down_dims: tuple[int, ...] = (128, 256)
    kernel_size: int = 3
    n_groups: int = 8
    step_embed_dim: int = 128

    def validate(self) -> None:
        _check(len(self.encoder_dims) >= 1 and all(d > 0 for d in self.encoder_dims), "bad encoder_dims")
        _check(self.point_scale > 0, "point_scale must be > 0")
        _check(self.point_radius >= 0, "point_radius must be >= 0 (0: no fall-off)")
        _check(len(self.down_dims) >= 1 and all(d > 0 for d in self.down_dims), "bad down_dims")
        _check(self.kernel_size % 2 == 1, "kernel_size must be odd")
        _check(all(d % self.n_groups == 0 for d in self.down_dims), "down_dims must divide by n_groups")


@dataclass
class DiffusionConfig:
    """How the action head generates a chunk: the paper's DDPM/DDIM diffusion, or flow matching.

    `ddim` (the paper): sample-predicting DDPM training and DDIM inference (diffusers schedulers).
    `flow`: rectified flow from noise to the action chunk (x_t = (1 - t) noise + t action), the
    network predicting the clean chunk; `inference_steps` Euler steps, and one step is exactly
    the network's prediction from pure noise, so a chunk costs one U-Net call.
    """

    head: Literal["ddim", "flow"] = "ddim"
    train_steps: int = 100
    """DDPM steps; for `flow`, the scale of the time fed to the step embedding (t in [0, 1) times this)."""
    inference_steps: int = 10
    beta_schedule: str = "squaredcos_cap_v2"
    prediction_type: Literal["sample", "epsilon"] = "sample"
    clip_sample: bool = True

    def validate(self) -> None:
        _check(self.head in ("ddim", "flow"), f"unknown head {self.head!r} (ddim or flow)")
        _check(1 <= self.inference_steps <= self.train_steps, "1 <= inference_steps <= train_steps")
        _check(self.prediction_type in ("sample", "epsilon"), "prediction_type is sample or epsilon")
        _check(self.head == "ddim" or self.prediction_type == "sample",
               "the flow head predicts the clean sample (prediction_type=sample)")


@dataclass
class AugmentConfig:
    """Spatially equivariant augmentation: a yaw about the current gripper position."""

    yaw: bool = True
    yaw_range: tuple[float, float] = (0.0, 6.283185307179586)
    """Uniform yaw range in radians; the paper draws from [0, 2pi)."""
    translate: float = 0.0
    """Half-width (metres) of a uniform jitter of points and h together; 0 = off."""
    cloud_draws: int = 1
    """SGP point samples drawn per recorded frame for training, each kept as a copy of its episode.
    Category sampling draws a random subset of each large category (table, arm, wall), and the
    encoder's output moves more between two draws of one frame than when the object moves 2 cm
    (scripts/metaworld_sensitivity.py); with one draw per frame the network can fit each frame's
    particular draw. More draws show it the same scene under different draws."""

    def validate(self) -> None:
        _check(self.yaw_range[0] <= self.yaw_range[1], "yaw_range must be (low, high)")
        _check(self.translate >= 0, "translate must be >= 0")
        _check(self.cloud_draws >= 1, "cloud_draws must be >= 1")


@dataclass
class PolicyConfig:
    """Everything that defines a policy: observation/action layout, SGP, model, diffusion."""

    sgp: SGPConfig = field(default_factory=SGPConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    n_obs_steps: int = 2
    horizon: int = 4
    n_action_steps: int = 1
    """Actions of a chunk to execute before the policy is asked again. The horizon starts at the
    current observation (not at the oldest one, as in DP3's code), so any n_action_steps <=
    horizon can be executed. 1 (replan every 10 Hz step) rather than the paper code's 3 of 4: on
    the diagnostic scenes it lifted push at k = 6 from 94/150 to 125/150 over three training
    seeds and sweep-into from 36/50 to 49/50 (docs/results.md, "Replanning every step"). Training
    never reads it; a checkpoint keeps the value it was trained with, `--set` changes it."""
    action_ensemble: str = "off"
    """With n_action_steps = 1, how the action executed now is taken from the chunks that predicted
    it: `off`, the newest chunk's first action; `gripper`, the newest chunk's motion with the
    gripper command averaged over every chunk of the last `horizon` calls that predicted this step
    (a close needs their agreement); `all`, every column averaged (ACT's temporal ensemble with
    equal weights). A deploy-time choice, like n_action_steps: training never reads it."""
    use_delta_yaw: bool = False
    """Append delta yaw as a fifth action column: [dx, dy, dz, gripper, dyaw]."""
    history_frame: HistoryFrame = "current"
    """Which reference frame the older observation steps are expressed in. `current` (the
    default): every step in the current step's frame, so the older h says where the gripper was
    a step ago (its motion) while the whole observation stays relative to the current gripper
    (translation-invariant, and the yaw augmentation about it still applies); GDP3's code keeps
    this motion too, in its absolute states. `own`: each step in its own gripper frame, so h's TCP
    is always 0 and the motion between the steps is invisible (checkpoints written before this
    field existed). The same for the base frame."""
    h_dim: int = 9
    preset: str = "sgd"
    format_version: int = FORMAT_VERSION

    @property
    def action_dim(self) -> int:
        return 5 if self.use_delta_yaw else 4

    def validate(self) -> PolicyConfig:
        self.sgp.validate()
        self.model.validate()
        self.diffusion.validate()
        self.augment.validate()
        _check(self.n_obs_steps >= 1, "n_obs_steps >= 1")
        _check(1 <= self.n_action_steps <= self.horizon, "1 <= n_action_steps <= horizon")
        _check(self.action_ensemble in ("off", "gripper", "all"),
               f"action_ensemble is off, gripper or all, not {self.action_ensemble!r}")
        _check(self.action_ensemble == "off" or self.n_action_steps == 1,
               "an action ensemble averages the chunks of consecutive steps: it needs n_action_steps = 1")
        _check(self.h_dim == 9, "h is 9 numbers: TCP xyz and two fingertip xyz")
        _check(self.history_frame in ("own", "current"), f"unknown history_frame {self.history_frame!r}")
        levels = len(self.model.down_dims) - 1
        _check(self.horizon % (2**levels) == 0, f"horizon {self.horizon} must divide by 2**{levels}")
        return self

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PolicyConfig:
        version = data.get("format_version")
        if version != FORMAT_VERSION:
            raise ConfigError(
                f"checkpoint config has format_version {version!r}; this sgdapp reads {FORMAT_VERSION}"
            )
        try:
            top = _with_defaults({k: v for k, v in data.items() if k not in ("sgp", "model", "diffusion", "augment")},
                                 history_frame="own")
            cfg = cls(
                sgp=_build(SGPConfig, data.get("sgp", {})),
                model=_build(ModelConfig, _with_defaults(data.get("model", {}), point_scale=1.0, point_radius=0.0)),
                diffusion=_build(DiffusionConfig, data.get("diffusion", {})),
                augment=_build(AugmentConfig, data.get("augment", {})),
                **_checked_fields(cls, top, skip=("sgp", "model", "diffusion", "augment")),
            )
        except TypeError as exc:
            raise ConfigError(f"config does not match this sgdapp: {exc}") from exc
        return cfg.validate()

    @classmethod
    def from_json(cls, text: str) -> PolicyConfig:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ConfigError(f"config is not valid JSON: {exc}") from exc
        if not isinstance(data, dict):
            raise ConfigError("config JSON must be an object")
        return cls.from_dict(data)


def _check(ok: bool, message: str) -> None:
    if not ok:
        raise ConfigError(message)


def _checked_fields(cls: type, data: dict[str, Any], skip: tuple[str, ...] = ()) -> dict[str, Any]:
    names = {f.name for f in dataclasses.fields(cls)} - set(skip)
    unknown = set(data) - names
    if unknown:
        raise ConfigError(f"unknown {cls.__name__} fields: {sorted(unknown)}")
    out = {}
    for f in dataclasses.fields(cls):
        if f.name in data:
            value = data[f.name]
            # JSON has no tuples; the dataclass defaults say which fields are tuples.
            default = f.default if f.default is not dataclasses.MISSING else None
            if isinstance(default, tuple) and isinstance(value, list):
                value = tuple(value)
            if default is not None and not _fits(default, value):
                raise ConfigError(f"{cls.__name__}.{f.name} must be {_kind_name(default)}, got {value!r}")
            out[f.name] = value
    return out


def _fits(default: Any, value: Any) -> bool:
    """Whether `value` has the kind of the field's default (tuples element by element)."""
    if isinstance(default, tuple):
        if not isinstance(value, tuple):
            return False
        return not default or all(_same_kind(default[0], v) for v in value)
    return _same_kind(default, value)


def _kind_name(default: Any) -> str:
    if isinstance(default, tuple):
        return f"a list of {type(default[0]).__name__}" if default else "a list"
    name = type(default).__name__
    return f"{'an' if name[0] in 'aeiou' else 'a'} {name}"


def _with_defaults(section: Any, **before: Any) -> Any:
    """A section with the values that checkpoints written before a field existed were trained with."""
    return {**before, **section} if isinstance(section, dict) else section


def _build(cls: type, data: dict[str, Any]) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"{cls.__name__} must be a JSON object")
    return cls(**_checked_fields(cls, data))


def apply_overrides(target: Any, assignments: list[str], sections: tuple[str, ...] = ()) -> None:
    """Set dataclass fields from `name=value` strings (`sgp.n_points=512`, `history_frame=current`).

    Values are JSON (`0.5`, `[64, 128]`, `true`), else taken as plain strings; lists become tuples
    where the field's default is a tuple. Unknown names and wrong types are a ConfigError, so a
    typo never trains a different policy than the one asked for.
    """
    for text in assignments:
        name, sep, raw = text.partition("=")
        if not sep or not name:
            raise ConfigError(f"--set expects NAME=VALUE, got {text!r}")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        *path, leaf = name.split(".")
        obj = target
        for part in path:
            if part not in sections or not hasattr(obj, part):
                raise ConfigError(f"unknown config section {part!r} in {name!r}")
            obj = getattr(obj, part)
        fields = {f.name: f for f in dataclasses.fields(obj)}
        if leaf not in fields or (not path and leaf in sections):
            raise ConfigError(f"unknown config field {name!r}; known: {', '.join(sorted(fields))}")
        current = getattr(obj, leaf)
        if isinstance(current, tuple) and isinstance(value, list):
            value = tuple(value)
        if current is not None and not _fits(current, value):
            raise ConfigError(f"{name} must be {_kind_name(current)}, got {value!r}")
        setattr(obj, leaf, value)


def _same_kind(current: Any, value: Any) -> bool:
    if isinstance(current, bool) or isinstance(value, bool):
        return isinstance(current, bool) and isinstance(value, bool)
    if isinstance(current, int | float):
        return isinstance(value, int | float) and (isinstance(current, float) or isinstance(value, int))
    return isinstance(value, type(current))
