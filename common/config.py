"""The training configuration: one frozen dataclass, presets as TOML files.

Every field says where its default comes from: the paper's section, or "our choice"
(docs/design.md §9 has them in one table).
A preset file (`common/presets/NAME.toml`) or a user's `--config FILE` may set any field;
an unknown field or a value of the wrong type is a `ValueError` (exit code 2 at the CLI).
A preset may start from another with `extends = "NAME"` and set only what differs.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from common.spec import (
    CAMERAS,
    COLLISION_PENALTY,
    DEFAULT_CAMERA,
    FRAME_SHAPE,
    MAX_STEPS,
    TURN_DEG,
    PolicyEnv,
    check_camera,
    check_clearance,
    check_collision_penalty,
    check_navigator_climb,
    check_sensor,
    check_turn,
    check_weight_init,
)

PRESET_DIR = Path(__file__).with_name("presets")


MAX_NETWORKS = 4
"""The most value networks a run trains (`TrainConfig.networks`): the weights message that
carries them all to the actors holds at most 16 MiB (`common.protocol.wire.MAX_BYTES`), and
each network is 3.6 MB of float32."""


@dataclass(frozen=True)
class TrainConfig:
    """Hyper-parameters shared by the learner and the actors."""

    # --- DQN (paper §III-F, docs/design.md §2)
    gamma: float = 0.99
    """Discount factor. Our choice."""
    batch_size: int = 32
    """Mini-batch size. Our choice."""
    lr: float = 1e-4
    """Adam learning rate. Our choice."""
    adam_eps: float = 1e-8
    """Adam's epsilon, added to the root of its second moment: PyTorch's default 1e-8, which
    every preset keeps; Rainbow and data-efficient Rainbow use 1.5e-4, which damps the steps
    of weights whose gradients are small and noisy. Our choice."""
    lr_end: float = 0.0
    """With > 0, the learning rate falls linearly from `lr` to this over the run's flights
    (`common.schedule.learning_rate`); 0 (the paper) keeps `lr`. Our choice."""
    update_every: int = 50
    """One mini-batch update per this many env steps, counted over all actors (paper §III-F)."""
    target_every: int = 500
    """Copy the value network into the target network every this many env steps (paper §III-F)."""
    target_tau: float = 0.0
    """With > 0, a Polyak-averaged target instead of copies: after every update the target
    moves this share of the way to the value network (BBF: 0.005), and `target_every` is
    unused; 0 (the paper) copies. Our choice."""
    replay_capacity: int = 50_000
    """Replay buffer size in transitions; frames are stored once. Our choice."""
    learning_starts: int = 500
    """No update before the replay holds this many transitions. Our choice."""
    double_dqn: bool = False
    """Double DQN target (van Hasselt 2016). Off in the paper."""
    huber: bool = False
    """Huber (smooth L1) instead of the squared TD error of eq. (5). Off in the paper."""
    demo_loss: float = 0.0
    """With > 0, DQfD's large-margin loss on the transitions that carry the planner's action
    (demonstration flights, `demo_fraction`, and labelled steps, `expert_labels`; Hester et al.
    2018, `learner.losses.margin_loss`), this many times it added to the TD loss:
    max_a [Q(s, a) + 0.8 (a != a_E)] - Q(s, a_E), a_E the planner's action, so that the
    planner's action stands 0.8 above every other; 0 adds none. Our choice."""
    advantage_learning: float = 0.0
    """With alpha > 0, advantage learning's targets (Bellemare et al. 2016;
    `learner.losses.advantage_learning_targets`): y - alpha (max_b Q_target(s, b) -
    Q_target(s, a)), which widens the gap between the best action's value and the others' by
    1 / (1 - alpha) (alpha = 0.9 in that paper) so that small errors of the network flip its
    choice less often. 0 (the paper): the Bellman targets. Our choice."""
    n_step: int = 1
    """n-step returns. 1 in the paper."""
    grad_clip: float = 0.0
    """Clip the gradient norm to this value; 0 disables. Our choice."""
    per_alpha: float = 0.0
    """Prioritized replay's exponent alpha (proportional, `learner.priority`); 0 samples
    uniformly (the paper). Ape-X: 0.6."""
    per_beta: float = 0.4
    """Prioritized replay's importance-weight exponent beta (Ape-X: 0.4); unused when
    `per_alpha` is 0."""
    dueling: bool = False
    """Dueling head (Wang et al. 2016; `common.network.QNetwork`): Q = V + A - mean(A) from
    the last hidden layer. Off in the paper."""
    policy_ema: float = 0.0
    """With > 0, what flies in evaluation, export and serving is an exponential moving
    average of the value network's weights, which moves this share of the way to them after
    every update (`learner.trainer.Trainer`); the actors still fly the value network itself.
    0 (the paper) flies the value network. Our choice."""
    networks: int = 1
    """How many value networks the learner trains, each with its own first weights and target
    network, all on the same batches (`learner.trainer.Trainer`); the actors, the evaluator
    and a policy file fly them as one, each action the argmax of the mean of their Q-values
    (`common.ensemble.QEnsemble`). A prioritized batch's new priorities are the mean of the
    networks' TD errors' magnitudes. 1 (the paper): one network. Our choice."""
    bootstrap: float = 1.0
    """With `networks` > 1, the share of the transitions each network trains on (Bootstrapped
    DQN's masks, Osband et al. 2016): transition i counts for network k with this probability,
    drawn once for the pair (`learner.losses.bootstrap_masks`), and weighs 1 / `bootstrap` in
    that network's loss where it counts, so the networks learn from different data. 1.0: every
    network on every transition. Our choice."""
    flight_state: bool = False
    """The network also takes the flight state beside the frames (`common.spec.FLIGHT_STATE`:
    the goal's height above the drone, the distance to it, the range straight down), which
    the navigator and an altimeter know; off (the paper): the frames alone. Our choice."""
    layer_norm: bool = False
    """Layer-normalise the first fully connected layer's outputs before their ReLU
    (`common.network.QNetwork`); off (the paper): no normalisation. Our choice."""
    init_seed: int = -1
    """Seed of the networks' first weights; -1 takes the run's seed. Set apart from the run's
    seed (which also draws the layouts, the ε draws and the replay's sampling), it tells what
    a run owes to its initialisation. Our choice."""
    weight_init: str = "torch"
    """How the networks' first weights are drawn (`common.network.initialise`): "torch",
    PyTorch's defaults, under which the features start small; "orthogonal", orthogonal
    hidden layers that keep the input's scale and a small output layer, biases 0. Our
    choice."""
    reset_every: int = 0
    """With > 0, BBF's resets (Schwarzer et al. 2023; `learner.trainer.Trainer.reset`): at
    every this many training flights before the run's last, the fully connected layers are
    drawn anew and the convolutions move halfway to a fresh draw (shrink and perturb); the
    target network takes the same weights, Adam starts over, and the replay is kept. 0 (the
    paper) never resets. Our choice."""
    augment_shift: int = 0
    """DrQ random shift of the learner's batches, in pixels (`learner.augment`; DrQ: 4 for
    84x84 frames); 0 (the paper) trains on the frames as they are."""
    augment_mirror: bool = False
    """Mirror half of each learner batch left to right (`learner.augment.random_mirror`):
    frames flipped, the action's and the planner's turn to the other side. False (the paper)
    trains on the transitions as flown. Our choice."""

    # --- exploration (paper §III-C)
    eps_start: float = 0.1
    """Initial ε (paper §III-C)."""
    eps_end: float = 0.001
    """Final ε (paper §III-C)."""
    eps_decay_steps: int = 20_000
    """Env steps (all actors) over which ε decays linearly from start to end. Our choice."""
    per_actor_eps: bool = False
    """Ape-X per-actor ε_i = ε^(1 + 7 i / (N - 1)) instead of one shared schedule (Horgan et
    al. 2018; `common.schedule`)."""
    random_warmup: bool = False
    """Every actor acts uniformly at random (ε = 1) until the cluster has taken
    `learning_starts` env steps, as DQN's replay start does (Mnih et al. 2015), and only
    then with the schedule's ε; off: the untrained network flies from the first step, with
    the schedule's ε. Our choice."""

    # --- service (docs/design.md §3)
    flights: int = 500
    """Stop training after this many training flights (paper §IV-C: 500)."""
    checkpoint_every: int = 100
    """Write a checkpoint every this many training flights (paper §IV-A)."""
    keep_checkpoints: int = 0
    """Keep only the latest this many checkpoints, deleting older ones as new ones are
    written; 0 keeps every one (the learning curves test them all). Our choice."""
    policy_every: int = 0
    """Also write a policy snapshot (the flying networks alone, no optimizer or replay:
    milliseconds) to `RUN_DIR/policies/` every this many training flights, between the
    checkpoints, for `evaluator --ensemble`; 0 writes none. Our choice."""
    publish_every: int = 10
    """Publish the weights every this many updates. Our choice."""
    transition_batch: int = 16
    """An actor sends its transitions in batches of at most this many (also at episode end)."""
    max_weights_lag_s: float = 30.0
    """An actor warns when it has not seen a new weights version for this long. Our choice."""
    pace_actors: bool = False
    """Hold the replay ratio both ways: actors wait whenever training is more than
    `2 * publish_every` updates behind (`common.schedule`). Off in the paper preset, whose
    learner keeps up with its ratio of 1 update per 50 steps."""

    # --- environment (docs/design.md §1)
    camera: str = DEFAULT_CAMERA
    """Depth camera mode (`common.spec.CAMERAS`): "default" renders 256x144 and resizes
    (the paper), "fast" renders 80x80, "wide" renders 80x80 with a 120° field of view,
    "wide-min" renders that view 240x80 and keeps the nearest of each 3 pixels across."""
    max_steps: int = MAX_STEPS
    """Episode step limit (truncation). Our choice."""
    depth_noise: float = 0.0
    """Gaussian depth noise of the actors' camera, standard deviation as a fraction of the
    depth (`common.sim.camera.corrupt`); 0 (the paper's clean frames) disables. Our choice."""
    dropout: float = 0.0
    """Chance that a pixel of the actors' camera has no return (reads 255, far); 0 disables.
    Our choice."""
    navigator_climb: float = 0.0
    """With > 0, the navigator also glides to the goal's altitude, at most this many m/s
    (`common.sim.navigator.navigator_climb_m_s`), on top of the action's climb; 0 (the paper)
    leaves the altitude to the DQN alone. Our choice."""
    turn_deg: float = TURN_DEG
    """The DQN's wide turn, degrees: its actions turn by it or by a third of it
    (`common.spec.action_table`); 15 (the paper: 15° and 5°) by default. Our choice."""
    hard_fraction: float = 0.0
    """Share of the training flights flown on the `train-hard` layouts instead of `train`
    (each flight drawn by its actor); 0 (the paper) flies `train` only. Our choice."""
    demo_fraction: float = 0.0
    """Share of the training flights an actor flies with the planner that knows the layout
    (`common.sim.planner.PlannerPilot`) instead of its ε-greedy network, each flight drawn by
    its actor; their transitions go to the replay like any other, as R2D3's demonstrations
    do (Paine et al. 2019), here flown online. They count among `flights`. 0 (the paper)
    flies none. Our choice."""
    demo_hard_fraction: float = 0.0
    """Share of the planner's flights (`demo_steps`' and `demo_fraction`'s) flown on the
    `train-hard` layouts, each drawn by its actor, instead of by `hard_fraction`: the network
    sees the planner pass the hard split's slaloms and column fields while its own flights
    keep to theirs. 0 (every preset) leaves the planner's flights to `hard_fraction`. Our
    choice."""
    demo_steps: int = 0
    """Every flight that begins before the learner has counted this many env steps is flown
    by the same planner, whatever `demo_fraction` draws: DQfD's pre-training phase (Hester et
    al. 2018), here online, so the network's first own flights start from weights trained on
    demonstrations only. The count is the learner's (carried by its weights), so a restarted
    actor does not fly them again. 0 (the paper) flies none. Our choice."""
    demo_updates: int = 0
    """Updates the learner makes on top of the replay ratio once it has counted `demo_steps`
    env steps, while the paced actors wait (`common.schedule.ReplayRatio`): DQfD's
    pre-training, counted in updates on the demonstrations as Hester et al. 2018 count it,
    not only in the env steps the planner flies. Needs `demo_steps` and `pace_actors`. 0
    (the paper) makes none. Our choice."""
    demo_target_every: int = 0
    """Copy the value network into the target network every this many of the `demo_updates`
    updates. `target_every` counts env steps, and none are flown while the actors wait, so 0
    (every preset) holds the target through them; DQfD copies its target every 10,000 of
    its pre-training updates (Hester et al. 2018). Needs `demo_updates` and a copied target
    (`target_tau` 0). Our choice."""
    expert_labels: float = 0.0
    """Share of the steps of the network's training flights on which the actor asks the same
    planner what it would do there (`PlannerPilot.advise`, each step drawn) and sends that
    action with the transition, for `demo_loss`: DAgger's expert labels on the learner's own
    states (Ross et al. 2011), as privileged experts teach drone policies (Loquercio et al.
    2021). 0 (the paper) labels none. Our choice."""
    clearance_penalty: float = 0.0
    """Reward the actors' flights lose per metre that a step ends nearer than
    `clearance_margin` to a solid (`common.sim.env.QuadNavEnv`); 0 (the paper) disables. The
    evaluator always scores the paper's reward. Our choice."""
    clearance_margin: float = 1.0
    """Metres from a solid within which `clearance_penalty` applies. Our choice."""
    collision_penalty: float = COLLISION_PENALTY
    """Reward the actors' flights lose on a collision (`common.sim.env.QuadNavEnv`); 50 is the
    paper's. The evaluator always scores the paper's reward. Our choice where it differs."""
    sticky_actions: float = 0.0
    """Probability that an actor's step repeats the previous action instead of the one chosen
    (Gymnasium's `StickyAction`; Machado et al. 2018 use 0.25), so that an answer left to the
    last decision may come a step late; the transition keeps the action chosen. 0 (the paper)
    repeats none; the evaluator never does. Our choice."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.eps_end <= self.eps_start <= 1.0:
            raise ValueError("need 0 <= eps_end <= eps_start <= 1")
        for name in ("batch_size", "update_every", "target_every", "replay_capacity",
                     "n_step", "flights", "checkpoint_every", "publish_every",
                     "transition_batch", "max_steps", "networks"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1")
        if self.networks > MAX_NETWORKS:
            raise ValueError(f"networks must be at most {MAX_NETWORKS} (one weights message "
                             f"carries them all), got {self.networks}")
        if self.lr <= 0 or self.lr_end < 0 or self.adam_eps <= 0:
            raise ValueError("need lr > 0, lr_end >= 0 and adam_eps > 0")
        for name in ("augment_shift", "keep_checkpoints", "reset_every", "policy_every",
                     "demo_loss", "demo_steps", "demo_updates", "demo_target_every"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0")
        if self.per_alpha < 0 or not 0.0 <= self.per_beta <= 1.0:
            raise ValueError("need per_alpha >= 0 and 0 <= per_beta <= 1")
        if not 0.0 <= self.advantage_learning < 1.0:
            raise ValueError(f"advantage_learning must be in [0, 1), got "
                             f"{self.advantage_learning}")
        for name in ("target_tau", "policy_ema"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if not 0.0 < self.bootstrap <= 1.0:
            raise ValueError(f"bootstrap must be in (0, 1], got {self.bootstrap}")
        if self.init_seed < -1:
            raise ValueError(f"init_seed must be -1 (the run's seed) or >= 0, got {self.init_seed}")
        check_weight_init(self.weight_init)
        if self.demo_updates and not (self.demo_steps and self.pace_actors):
            raise ValueError("demo_updates needs demo_steps > 0 and pace_actors (the actors "
                             "wait while the learner makes them)")
        if self.demo_target_every and not (self.demo_updates and not self.target_tau):
            raise ValueError("demo_target_every needs demo_updates > 0 and a copied target "
                             "(target_tau = 0)")
        if self.demo_hard_fraction and not (self.demo_steps or self.demo_fraction):
            raise ValueError("demo_hard_fraction needs the planner's flights (demo_steps > 0 "
                             "or demo_fraction > 0)")
        for name in ("hard_fraction", "demo_fraction", "demo_hard_fraction", "expert_labels"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if not 0.0 <= self.sticky_actions < 1.0:
            raise ValueError(f"sticky_actions must be in [0, 1), got {self.sticky_actions}")
        check_camera(self.camera)
        if self.augment_mirror and CAMERAS[self.camera].image_px != FRAME_SHAPE:
            direct = ", ".join(m for m, c in CAMERAS.items() if c.image_px == FRAME_SHAPE)
            raise ValueError(f"augment_mirror needs a camera that renders the frame directly "
                             f"({direct}), not {self.camera!r}")
        check_sensor(self.depth_noise, self.dropout)
        check_navigator_climb(self.navigator_climb)
        check_turn(self.turn_deg)
        check_clearance(self.clearance_penalty, self.clearance_margin)
        check_collision_penalty(self.collision_penalty)

    @property
    def policy_env(self) -> PolicyEnv:
        """The env settings its policies are trained in, and so fly in."""
        return PolicyEnv(self.camera, self.max_steps, self.navigator_climb, self.turn_deg)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise ValueError(f"unknown config field(s): {', '.join(unknown)}")
        for key, value in data.items():
            want = type(getattr(cls(), key))
            if want is float and isinstance(value, int) and not isinstance(value, bool):
                value = float(value)
            if type(value) is not want:
                raise ValueError(f"config field {key!r} must be {want.__name__}, got {value!r}")
            data = {**data, key: value}
        return cls(**data)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def preset_names() -> list[str]:
    return sorted(p.stem for p in PRESET_DIR.glob("*.toml"))


def load_config(preset: str | None = None, path: str | Path | None = None) -> TrainConfig:
    """The preset `preset` (default `paper`), overridden by the TOML file `path` if given."""
    data = _preset_data(preset or "paper", ())
    if path is not None:
        data.update(_read_toml(Path(path)))
    return TrainConfig.from_dict(data)


def _preset_data(name: str, chain: tuple[str, ...]) -> dict[str, Any]:
    """The fields of preset `name`, those of the preset it `extends` first."""
    preset_file = PRESET_DIR / f"{name}.toml"
    if not preset_file.is_file():
        raise ValueError(f"unknown preset {name!r} (known: {', '.join(preset_names())})")
    if name in chain:
        raise ValueError(f"presets extend each other in a loop: {' -> '.join((*chain, name))}")
    data = _read_toml(preset_file)
    base = data.pop("extends", None)
    if base is None:
        return data
    if not isinstance(base, str):
        raise ValueError(f"preset {name!r}: extends must be a preset name, not {base!r}")
    return {**_preset_data(base, (*chain, name)), **data}


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except OSError as e:
        raise ValueError(f"cannot read config {path}: {e.strerror}") from None
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"config {path} is not valid TOML: {e}") from None
