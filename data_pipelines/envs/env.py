"""The batched environment: `make(task, num_envs)`, then `reset(seeds)` / `step(actions)`.

One `GripperEnv` steps `num_envs` episodes of one task together (numpy, vectorised over
episodes). A control step (20 Hz) runs `substeps` physics steps (100 Hz, 200 Hz with a TAC-02
fingertip: the taxel rate): gripper and wrist servos (`gripper`), the Winkler contact and brush
friction of both fingertips with the quasi-static load balance of the object (`grasp`), gravity,
the table and the finger flexure; contact geometry (the object's pose on each pad) is updated
once per control step. Taxel frames come at the sensor's rate (Xela's 100 Hz: every physics step
at 100 Hz), optical frames at 20 Hz (once per control step), each from the dataset's sensor model
(`fingertips`). Each episode draws everything from its own
seed (object, sensor noise, F/T noise), and its numbers do not depend on the batch it runs in.

Observations (float32 unless said):
  qpos       [E, 3]      aperture (mm), wrist height (mm), wrist angle (rad)
  wrench     [E, 2, 6]   per fingertip, in its frame: force the object exerts (N), torque (N*m),
                         with the F/T noise of the dataset's rig
  tactile    2 x [E, *window]  each fingertip's raw 0.2 s window, stored dtype and units
  reference  2 x [E, *frame]   its contact-free frame (what `htt_jax.encode` subtracts)
A finished episode (`done`) keeps its last observation and outcome until the next `reset`.
"""

from __future__ import annotations

import dataclasses
import math
import zlib

import numpy as np

from data_pipelines.envs import fingertips as env_fingertips
from data_pipelines.envs import grasp, gripper, tasks
from data_pipelines.sim import episodes as sim_episodes
from data_pipelines.sim import objects as sim_objects

DEFAULT_FINGERTIPS = ("gsmini", "xela")
PHYSICS_HZ = 100.0  # at least; a faster taxel sensor sets the physics rate
FREE_HEIGHT_MM = -1.0  # a fingertip that does not touch sees the object this far off its gel
TRAVEL_MM = 6.0  # how far the object may move on a pad within an episode (texture raster margin)
_CELL_FIELDS = ("sx", "sy", "slipping", "gap")
GEOMETRY_TOLERANCE_MM = 1e-3  # a pad's view of the object is resampled once it moved this far
RENDER_TOLERANCE_MM = 1e-2    # and its gel image re-rendered (`GripperEnv._optical_frames`)


@dataclasses.dataclass(frozen=True)
class EnvSpec:
  """What a policy needs to know about an environment.

  task, fingertips; action_dim (`gripper.ACTION_NAMES`), qpos_dim (`gripper.QPOS_NAMES`);
  control_hz; max_steps (then "timeout"); success: the success criterion in words;
  window_shapes, frame_shapes: per fingertip, its raw window and reference frame;
  z_range: the wrist height (mm) that action 1 spans; outcomes: the outcome names.
  """

  task: str
  fingertips: tuple[str, str]
  action_dim: int
  qpos_dim: int
  control_hz: float
  max_steps: int
  success: str
  action_names: tuple[str, ...]
  qpos_names: tuple[str, ...]
  window_shapes: tuple[tuple[int, ...], tuple[int, ...]]
  frame_shapes: tuple[tuple[int, ...], tuple[int, ...]]
  physics_hz: float
  z_range: tuple[float, float]
  outcomes: tuple[str, ...] = tasks.OUTCOMES


@dataclasses.dataclass
class GraspState:
  """The physical state of E episodes: [E] arrays unless noted.

  opening: fingers' opening beyond the object, per side, mm; grip: normal force per finger, N;
  wrist_z (mm), wrist_v (mm/s), wrist_angle (rad); obj_z: the object's height (lift: its bottom
  above the table; align: the rod tip's height above the hole when vertical), mm; obj_v: mm/s;
  on_table: bool; load: the friction force the fingertips carry (= the flexure's force), N;
  slide: the object's displacement down relative to the fingertips since the grasp began, mm;
  ref: obj_z + slide + load / k_flexure - wrist_z while gripping (a constant of the grasp);
  gripping: bool, at the last physics step; centre [E, 2, 2]: the object's position on each pad
  (mm); angle [E, 2]: its rotation on each pad; depth [E, 2]: each pad's penetration, mm;
  *_target: the last commanded targets; steps, held_steps: counters; outcome: `tasks.OUTCOMES`
  code; peak_grip, max_slide: extremes so far; slip_fraction [E, 2]: of each contact patch.
  sx, sy, slipping: per fingertip, [C, E] brush state on its physics cells (cells first);
  gap: per fingertip, [C, E] the object's height above each gel cell (mm) at gap_pose [E, 2, 3]
  (centre x, y and angle times the pad's half width, mm), resampled when the object moved.
  """

  opening: np.ndarray
  grip: np.ndarray
  wrist_z: np.ndarray
  wrist_v: np.ndarray
  wrist_angle: np.ndarray
  obj_z: np.ndarray
  obj_v: np.ndarray
  on_table: np.ndarray
  load: np.ndarray
  slide: np.ndarray
  ref: np.ndarray
  gripping: np.ndarray
  centre: np.ndarray
  angle: np.ndarray
  depth: np.ndarray
  grip_target: np.ndarray
  z_target: np.ndarray
  angle_target: np.ndarray
  steps: np.ndarray
  held_steps: np.ndarray
  outcome: np.ndarray
  peak_grip: np.ndarray
  max_slide: np.ndarray
  slip_fraction: np.ndarray
  sx: list
  sy: list
  slipping: list
  gap: list
  gap_pose: np.ndarray

  def take(self, idx: np.ndarray) -> GraspState:
    """A copy of episodes `idx`."""
    out = {}
    for f in dataclasses.fields(self):
      v = getattr(self, f.name)
      out[f.name] = [a[:, idx] for a in v] if f.name in _CELL_FIELDS else v[idx]
    return GraspState(**out)

  def put(self, idx: np.ndarray, sub: GraspState) -> None:
    """Writes `sub` (from `take(idx)`) back into episodes `idx`."""
    for f in dataclasses.fields(self):
      v, s = getattr(self, f.name), getattr(sub, f.name)
      if f.name in _CELL_FIELDS:
        for a, b in zip(v, s):
          a[:, idx] = b
      else:
        v[idx] = s


@dataclasses.dataclass
class EpisodeParams:
  """Per-episode constants, [E] arrays; per-fingertip ones as pairs of [E] arrays.

  mass (kg), crush (N), width (mm), holding (N, the least grip that holds the object, lift),
  theta (rad, the rod's in-grasp angle, align); per fingertip: mu (static friction of the object
  on that gel), k_eff, kt_eff (normal and shear moduli of gel and object in series, N/mm^3),
  share (the gel's share of the penetration), zero (height offset putting first touch at 0, mm).
  """

  mass: np.ndarray
  crush: np.ndarray
  width: np.ndarray
  holding: np.ndarray
  theta: np.ndarray
  mu: tuple
  k_eff: tuple
  kt_eff: tuple
  share: tuple
  zero: tuple

  def take(self, idx: np.ndarray) -> EpisodeParams:
    out = {}
    for f in dataclasses.fields(self):
      v = getattr(self, f.name)
      out[f.name] = tuple(a[idx] for a in v) if isinstance(v, tuple) else v[idx]
    return EpisodeParams(**out)


def _load_direction(finger: int, angle: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """World down in pad `finger`'s frame [E] (pad 1 is pad 0 mirrored in x)."""
  ux = -np.sin(angle) if finger == 0 else np.sin(angle)
  return ux, np.cos(angle)


class GripperEnv:
  """E episodes of one task on a parallel gripper with two tactile fingertips (module docstring)."""

  def __init__(self, task: str, num_envs: int, fingertips=DEFAULT_FINGERTIPS,
               optical_shape: tuple[int, int] = env_fingertips.DEFAULT_OPTICAL_SHAPE, render: bool = True):
    if task not in tasks.TASKS_BY_NAME:
      raise ValueError(f"unknown task {task!r}; tasks: {list(tasks.TASKS)}")
    fingertips = tuple(fingertips)
    if len(fingertips) != 2:
      raise ValueError(f"a parallel gripper has 2 fingertips, got {fingertips!r}")
    for name in fingertips:
      env_fingertips.check_sensor(name)
    if int(num_envs) != num_envs or num_envs < 1:
      raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
    self.task = tasks.TASKS_BY_NAME[task]
    self.num_envs = int(num_envs)
    self.render = bool(render)
    self.fingers = tuple(env_fingertips.Fingertip(name, optical_shape) for name in fingertips)
    rates = [f.spec.rate_hz for f in self.fingers if not f.is_optical]
    self.physics_hz = max([PHYSICS_HZ] + rates)
    self.substeps = int(round(self.physics_hz / gripper.CONTROL_HZ))
    self.dt = 1.0 / self.physics_hz
    self.frames_per_step = []
    for f in self.fingers:
      per_step = f.spec.rate_hz / gripper.CONTROL_HZ
      if abs(per_step - round(per_step)) > 1e-9 or (not f.is_optical and self.substeps % round(per_step)):
        raise ValueError(f"fingertip {f.name!r}: {f.spec.rate_hz:g} Hz is not a multiple of the "
                         f"{gripper.CONTROL_HZ:g} Hz control rate dividing the {self.physics_hz:g} Hz physics")
      self.frames_per_step.append(int(round(per_step)))
    self.spec = EnvSpec(
        task=self.task.name, fingertips=fingertips, action_dim=len(gripper.ACTION_NAMES),
        qpos_dim=len(gripper.QPOS_NAMES), control_hz=gripper.CONTROL_HZ, max_steps=self.task.max_steps,
        success=self.task.success, action_names=gripper.ACTION_NAMES, qpos_names=gripper.QPOS_NAMES,
        window_shapes=tuple(f.window_shape for f in self.fingers),
        frame_shapes=tuple(f.frame_shape for f in self.fingers), physics_hz=self.physics_hz,
        z_range=tuple(self.task.z_range))
    self._task_code = zlib.crc32(self.task.name.encode())
    self._state: GraspState | None = None

  @property
  def action_dim(self) -> int:
    return self.spec.action_dim

  @property
  def qpos_dim(self) -> int:
    return self.spec.qpos_dim

  # -------------------------------------------------------------------------------------------
  # reset

  def reset(self, seeds) -> dict:
    """Starts one episode per seed ([num_envs] non-negative ints); returns the first observation."""
    seeds = np.asarray(seeds)
    if seeds.shape != (self.num_envs,) or not np.issubdtype(seeds.dtype, np.integer) or (seeds < 0).any():
      raise ValueError(f"seeds must be non-negative integers of shape [num_envs={self.num_envs}], got "
                       f"{seeds.dtype} {seeds.shape}")
    self.seeds = seeds.astype(np.int64)
    scales = tuple(f.friction_scale for f in self.fingers)
    draws, self._surfaces, self._rngs = [], [[], []], {"sensor0": [], "sensor1": [], "ft": []}
    for seed in self.seeds:
      obj_seq, s0, s1, ft = np.random.SeedSequence([int(seed), self._task_code]).spawn(4)
      rng = np.random.default_rng(obj_seq)
      draw = self.task.sample(rng, scales)
      draws.append(draw)
      for i, f in enumerate(self.fingers):
        reach = math.hypot(f.pad.width_mm, f.pad.height_mm) / 2 + 1.0
        self._surfaces[i].append(sim_objects.Surface(draw.sides[i], rng, 2 * (reach + TRAVEL_MM), f.texel_mm()))
      for key, seq in zip(("sensor0", "sensor1", "ft"), (s0, s1, ft)):
        self._rngs[key].append(np.random.default_rng(seq))
    self._params = self._episode_params(draws)
    self._state = self._initial_state(draws)
    everyone, st = np.arange(self.num_envs), self._state
    self._params.zero = tuple(
        (self._heights(i, st.centre[:, i], st.angle[:, i], everyone, f.cell_x, f.cell_y, zero=False)
         + f.dome[:, None]).min(axis=0) for i, f in enumerate(self.fingers))
    e = self.num_envs
    self._qpos = np.zeros((e, self.qpos_dim), np.float32)
    self._wrench = np.zeros((e, 2, 6), np.float32)
    self._windows, self._references, self._taxel_states = [], [], []
    self._render_key, self._render_image = [], []
    for i, f in enumerate(self.fingers):
      optical = self.render and f.is_optical
      self._render_key.append(np.full((e, 4), np.nan) if optical else None)
      self._render_image.append(np.zeros((e,) + f.frame_shape, np.float32) if optical else None)
      self._windows.append(np.zeros((e,) + f.window_shape, f.dtype) if self.render else None)
      ref = np.zeros((e,) + f.frame_shape, f.dtype) if self.render else None
      states = None
      if self.render:
        rngs = self._rngs[f"sensor{i}"]
        if f.is_optical:
          rest = np.broadcast_to(f.renderer.background, (e,) + f.frame_shape)
          ref[:] = f.renderer.finish(rest, np.zeros((e,) + f.frame_shape[:2] + (2,), np.float32), rngs)
        else:
          states, ref[:] = f.stream.start(rngs)
      self._references.append(ref)
      self._taxel_states.append(states)
    # 0.2 s of holding still fills the windows (and settles a rod that starts in the grasp).
    hold = (self._state.grip_target.copy(), self._state.z_target.copy(), self._state.angle_target.copy())
    for _ in range(max(f.spec.frames_per_window // k for f, k in zip(self.fingers, self.frames_per_step))):
      self._advance(np.arange(e), hold, check=False)
    self._state.steps[:] = 0
    return self._observation()

  def _episode_params(self, draws: list[tasks.Draw]) -> EpisodeParams:
    mass = np.array([d.mass_kg for d in draws])
    stiffness = np.array([d.sides[0].stiffness for d in draws])
    mu, k_eff, kt_eff, share = [], [], [], []
    for i, f in enumerate(self.fingers):
      mu.append(np.array([d.sides[i].friction for d in draws]) * f.friction_scale)
      k, s = f.pad.normal_stiffness, stiffness
      k_eff.append(k * s / (k + s))
      share.append(s / (k + s))
      kt, st = f.pad.shear_stiffness, 0.4 * stiffness  # as sim.episodes.simulate_side
      kt_eff.append(kt * st / (kt + st))
    return EpisodeParams(mass=mass, crush=np.array([d.crush_n for d in draws]),
                         width=np.array([d.width_mm for d in draws]),
                         holding=np.array([d.extras.get("holding_n", 0.0) for d in draws]),
                         theta=np.array([d.extras.get("theta", 0.0) for d in draws]),
                         mu=tuple(mu), k_eff=tuple(k_eff), kt_eff=tuple(kt_eff), share=tuple(share),
                         zero=(np.zeros(len(draws)), np.zeros(len(draws))))

  def _initial_state(self, draws: list[tasks.Draw]) -> GraspState:
    e = len(draws)
    zeros = np.zeros(e)
    grip = np.array([d.grip_n for d in draws])
    wrist = np.array([d.wrist_mm for d in draws])
    return GraspState(
        opening=np.array([d.opening_mm for d in draws]), grip=grip, wrist_z=wrist, wrist_v=zeros.copy(),
        wrist_angle=zeros.copy(), obj_z=wrist.copy() if not self.task.has_table else zeros.copy(),
        obj_v=zeros.copy(), on_table=np.full(e, self.task.has_table), load=zeros.copy(), slide=zeros.copy(),
        ref=zeros.copy(), gripping=grip > 0, centre=np.array([d.centre_mm for d in draws], np.float64),
        angle=np.array([d.angle for d in draws], np.float64), depth=np.zeros((e, 2)), grip_target=grip.copy(),
        z_target=wrist.copy(), angle_target=zeros.copy(), steps=np.zeros(e, np.int64),
        held_steps=np.zeros(e, np.int64), outcome=np.zeros(e, np.int8), peak_grip=grip.copy(),
        max_slide=zeros.copy(), slip_fraction=np.zeros((e, 2)),
        sx=[np.zeros((f.cells, e)) for f in self.fingers], sy=[np.zeros((f.cells, e)) for f in self.fingers],
        slipping=[np.zeros((f.cells, e), bool) for f in self.fingers],
        gap=[np.zeros((f.cells, e)) for f in self.fingers], gap_pose=np.full((e, 2, 3), np.nan))

  # -------------------------------------------------------------------------------------------
  # step

  def step(self, actions) -> tuple[dict, np.ndarray, dict]:
    """Advances every running episode by one control step; returns (obs, done, info)."""
    if self._state is None:
      raise RuntimeError("step() before reset(): call env.reset(seeds) first")
    actions = np.asarray(actions)
    if actions.shape != (self.num_envs, self.action_dim) or not np.issubdtype(actions.dtype, np.floating):
      raise ValueError(f"actions must be float [num_envs={self.num_envs}, action_dim={self.action_dim}] "
                       f"({', '.join(gripper.ACTION_NAMES)}), got {actions.dtype} {actions.shape}")
    if not np.isfinite(actions).all():
      raise ValueError(f"actions must be finite; episodes {np.flatnonzero(~np.isfinite(actions).all(1)).tolist()} "
                       "are not")
    active = np.flatnonzero(self._state.outcome == tasks.RUNNING)
    if active.size:
      self._advance(active, gripper.targets(actions[active], self.task.z_range), check=True)
    return self._observation(), self._state.outcome != tasks.RUNNING, self._info()

  def expert_actions(self) -> np.ndarray:
    """float32 [num_envs, action_dim]: the task's scripted expert (privileged state)."""
    if self._state is None:
      raise RuntimeError("expert_actions() before reset()")
    grip, z, angle = self.task.expert(self._state, self._params)
    return gripper.actions(grip, z, angle, self.task.z_range)

  def privileged(self) -> dict:
    """Hidden per-episode parameters ([num_envs] arrays; not observations): mass_kg, friction
    (per fingertip: the object's static friction on that gel), crush_n, holding_n (lift: the least
    grip per finger that holds the object at the wrist's peak acceleration), theta_rad (align:
    the rod's in-grasp angle on fingertip 0)."""
    par = self._params
    return {"mass_kg": par.mass.copy(), "friction": np.stack(par.mu, 1), "crush_n": par.crush.copy(),
            "holding_n": par.holding.copy(), "theta_rad": par.theta.copy()}

  def contact(self, finger: int) -> dict:
    """Privileged contact fields of fingertip `finger` on its physics grid, [num_envs, ny, nx]:
    pressure (N/mm^2), stretch ([..., 2], mm: the gel surface's shear), slipping (bool)."""
    f, st = self.fingers[finger], self._state
    shape = (self.num_envs,) + f.pad.shape
    depth = np.where(st.gripping, st.depth[:, finger], -np.inf)
    pressure = self._params.k_eff[finger][None] * np.maximum(depth[None] - st.gap[finger], 0.0)
    stretch = np.stack([st.sx[finger].T, st.sy[finger].T], -1).reshape(shape + (2,))
    return {"pressure": pressure.T.reshape(shape), "stretch": stretch,
            "slipping": st.slipping[finger].T.reshape(shape) & (pressure.T.reshape(shape) > 0)}

  def _advance(self, idx: np.ndarray, targets, check: bool) -> None:
    st, par = self._state.take(idx), self._params.take(idx)
    st.grip_target, st.z_target, st.angle_target = (np.asarray(t, np.float64) for t in targets)
    parts = self._physics(st, par, idx, check)
    if self.render:
      self._sense(st, par, idx, parts)
    self._measure(st, par, idx, parts)
    st.steps += 1
    if check:
      done = self.task.progress(st, par)
      st.outcome = np.where(st.outcome == tasks.RUNNING, done, st.outcome).astype(np.int8)
      st.outcome[(st.outcome == tasks.RUNNING) & (st.steps >= self.task.max_steps)] = tasks.TIMEOUT
    self._state.put(idx, st)

  def _heights(self, finger: int, centre: np.ndarray, angle: np.ndarray, idx: np.ndarray, x: np.ndarray,
               y: np.ndarray, zero: bool = True) -> np.ndarray:
    """[P, E] object heights (mm) at pad points (x, y) ([P] or [H, W] -> P = H * W) of episodes idx
    (global indices) at poses centre [E, 2], angle [E] on pad `finger`."""
    x2, y2 = np.asarray(x, np.float32).reshape(1, -1), np.asarray(y, np.float32).reshape(1, -1)
    out = np.empty((x2.size, len(idx)))
    for j, e in enumerate(idx):
      h = self._surfaces[finger][e].heights(x2, y2, centre[j][None], angle[j:j + 1], centre[j][None])[0, 0]
      out[:, j] = h - (self._params.zero[finger][e] if zero else 0.0)
    return out

  def _gaps(self, st: GraspState, idx: np.ndarray) -> None:
    """Refreshes st.gap (object height above each gel cell, mm) where the object moved on a pad."""
    for i, f in enumerate(self.fingers):
      pose = np.concatenate([st.centre[:, i], st.angle[:, i, None] * f.pad.width_mm / 2], axis=1)
      moved = ~(np.abs(pose - st.gap_pose[:, i]).max(axis=1) <= GEOMETRY_TOLERANCE_MM)
      cols = np.flatnonzero(moved)
      if cols.size:
        st.gap[i][:, cols] = self._heights(i, st.centre[cols, i], st.angle[cols, i], idx[cols], f.cell_x,
                                           f.cell_y) + f.dome[:, None]
        st.gap_pose[cols, i] = pose[cols]

  def _physics(self, st: GraspState, par: EpisodeParams, idx: np.ndarray, check: bool) -> list[dict]:
    """One control step of mechanics for episodes idx; returns per fingertip the contact fields
    the sensors read (cells [K, E] with `valid`, `count`; pressure, stretch; per-step records)."""
    steps, dt, n = self.substeps, self.dt, len(idx)
    grips, wz, wa, turn = (np.empty((steps, n)) for _ in range(4))
    g, o, z, v, phi = st.grip, st.opening, st.wrist_z, st.wrist_v, st.wrist_angle
    for j in range(steps):
      g, o = gripper.grip_step(g, o, st.grip_target, dt)
      z, v, a = gripper.wrist_step(z, v, st.z_target, dt)
      phi = gripper.turn_step(phi, st.angle_target, dt)
      grips[j], wz[j], wa[j], turn[j] = g, z, a, phi
    st.opening, st.wrist_v = o, v

    # Contact geometry at this control step's pose: the cells that may touch, at what depth.
    self._gaps(st, idx)
    cols = np.arange(n)[None]
    parts = []
    for i, f in enumerate(self.fingers):
      gap = st.gap[i]
      depth = grasp.depths_for_force(grasp.sort_gaps(gap), grips, par.k_eff[i], f.pad.cell_area)  # [S, E]
      near = gap < depth.max(axis=0)[None]
      count = near.sum(axis=0)
      cells = np.argsort(~near, axis=0, kind="stable")[:max(int(count.max()), 1)]   # [K, E], ascending
      valid = np.arange(len(cells))[:, None] < count[None]
      k = len(cells)
      parts.append(dict(
          cells=cells, valid=valid, count=count, depth=depth, x=f.cell_x[cells], y=f.cell_y[cells],
          gap=np.where(valid, gap[cells, cols], np.inf), sx=np.where(valid, st.sx[i][cells, cols], 0.0),
          sy=np.where(valid, st.sy[i][cells, cols], 0.0), slipping=valid & st.slipping[i][cells, cols],
          k_eff=np.broadcast_to(par.k_eff[i], (k, n)), limit=np.broadcast_to(par.mu[i] / par.kt_eff[i], (k, n)),
          weight=np.broadcast_to(par.kt_eff[i] * f.pad.cell_area, (k, n)), sign=np.full(k, 1.0 if i == 0 else -1.0),
          depth_cells=np.broadcast_to(depth[:, None, :], (steps, k, n)), records=None if f.is_optical else []))
    split = len(parts[0]["cells"])
    both = {key: np.concatenate([parts[0][key], parts[1][key]], axis=1 if key == "depth_cells" else 0)
            for key in ("gap", "sx", "sy", "slipping", "k_eff", "limit", "weight", "sign", "depth_cells")}
    sign = both["sign"][:, None]

    weight = par.mass * gripper.G
    for j in range(steps):
      grip, gripping = grips[j], grips[j] > 0
      new = gripping & ~st.gripping
      st.slide = np.where(new | ~gripping, 0.0, st.slide)
      st.load = np.where(new | ~gripping, 0.0, st.load)
      z_before = st.wrist_z
      st.ref = np.where(new, z_before - st.obj_z, st.ref)
      pressure = both["k_eff"] * np.maximum(both["depth_cells"][j] - both["gap"], 0.0)
      ux0, uy = _load_direction(0, turn[j])  # pad 1's x is pad 0's mirrored: sign = -1 on its rows
      patch = grasp.Patch(both["sx"], both["sy"], both["slipping"], both["limit"] * pressure,
                          (pressure > 0).astype(np.float64), sign * ux0, uy, both["weight"], tasks.KINETIC_RATIO)
      dz = wz[j] - z_before
      table = st.on_table & gripping
      airborne_rhs = par.mass * (gripper.G + wa[j] / 1000.0)
      kappa = np.where(table, gripper.FLEXURE_N_MM, 0.0)
      sol = grasp.solve_slide(patch, kappa, np.where(table, st.load + gripper.FLEXURE_N_MM * dz, airborne_rhs))
      liftoff = table & (st.load + gripper.FLEXURE_N_MM * (dz - sol.slide) > weight)
      if liftoff.any():
        lifted = grasp.solve_slide(patch, np.zeros(n), airborne_rhs)
        sol = grasp.Slide(*(np.where(liftoff, getattr(lifted, k.name), getattr(sol, k.name))
                            for k in dataclasses.fields(grasp.Slide) if k.name != "state"))
      on_table = st.on_table & ~liftoff
      table = on_table & gripping
      gross = ~on_table & (sol.saturated | ~gripping)
      # Gross slip or free fall: the object moves under gravity and the saturated friction.
      friction = np.where(gross & gripping, sol.capacity, 0.0)
      obj_v = np.where(gross, st.obj_v + (friction / par.mass - gripper.G) * 1000.0 * dt, st.obj_v)
      obj_z_free = st.obj_z + obj_v * dt
      kinematic = np.where(gripping, wz[j] - friction / gripper.FLEXURE_N_MM - obj_z_free - st.ref - st.slide, 0.0)
      commit = np.where(gross, np.maximum(kinematic, sol.slide), sol.slide)
      reuse = sol.state is not None and np.array_equal(commit, sol.slide)
      both["sx"], both["sy"], both["slipping"] = sol.state if reuse else patch.step(commit)
      load = patch.force(both["sx"], both["sy"])
      moved = np.where(gross, kinematic, np.where(gripping, commit, 0.0))  # the object, down the pads
      for i in range(2):
        ux, uy = _load_direction(i, turn[j])
        st.centre[:, i, 0] += moved * ux
        st.centre[:, i, 1] += moved * uy
      st.slide = np.where(gripping, st.slide + moved, 0.0)
      st.load = np.where(gripping, load, 0.0)
      held_z = wz[j] - st.load / gripper.FLEXURE_N_MM - st.slide - st.ref
      stick = gripping & ~on_table & ~gross
      old_z = st.obj_z
      st.obj_z = np.where(gross, obj_z_free, np.where(stick, held_z, old_z))
      st.obj_v = np.where(gross, obj_v, np.where(stick, (held_z - old_z) / dt, 0.0))
      if self.task.has_table:
        landed = ~on_table & (st.obj_z <= 0.0)
        st.obj_z, st.obj_v = np.where(landed, 0.0, st.obj_z), np.where(landed, 0.0, st.obj_v)
        st.ref = np.where(landed & gripping, wz[j] - st.load / gripper.FLEXURE_N_MM - st.slide, st.ref)
        on_table = on_table | landed
      st.on_table, st.gripping, st.grip, st.wrist_z, st.wrist_angle = on_table, gripping, grip, wz[j], turn[j]
      for i, p in enumerate(parts):
        rows = slice(0, split) if i == 0 else slice(split, None)
        p["pressure"], p["sx"], p["sy"], p["slipping"] = (
            pressure[rows], both["sx"][rows], both["sy"][rows], both["slipping"][rows])
        if p["records"] is not None:
          p["records"].append((p["pressure"], p["sx"], p["sy"]))
      st.peak_grip = np.maximum(st.peak_grip, grip)
      st.max_slide = np.maximum(st.max_slide, np.abs(st.slide))
      if check:
        crush = grip > par.crush
        let_go = st.grip_target <= gripper.GRIP_OPEN_N
        drop = ~on_table & (~gripping | let_go & (np.abs(st.slide) > tasks.SLIP_LIMIT_MM))  # released in the air
        slip = gripping & (np.abs(st.slide) > tasks.SLIP_LIMIT_MM)
        event = np.where(crush, tasks.CRUSH, np.where(drop, tasks.DROP, np.where(slip, tasks.SLIP, tasks.RUNNING)))
        st.outcome = np.where(st.outcome == tasks.RUNNING, event, st.outcome).astype(np.int8)

    for i, (f, p) in enumerate(zip(self.fingers, parts)):
      st.depth[:, i] = np.where(np.isfinite(p["depth"][-1]), p["depth"][-1], 0.0)
      rows, where = p["cells"][p["valid"]], np.broadcast_to(cols, p["cells"].shape)[p["valid"]]
      for name in ("sx", "sy", "slipping"):
        full = np.zeros((f.cells, n), bool if name == "slipping" else np.float64)
        full[rows, where] = p[name][p["valid"]]
        getattr(st, name)[i] = full
      touching = p["pressure"] > 0
      st.slip_fraction[:, i] = grasp.cell_sum((p["slipping"] & touching).astype(np.float64)) / np.maximum(
          grasp.cell_sum(touching.astype(np.float64)), 1.0)
    return parts

  # -------------------------------------------------------------------------------------------
  # sensors

  def _sense(self, st: GraspState, par: EpisodeParams, idx: np.ndarray, parts: list[dict]) -> None:
    """Renders the new tactile frames of episodes idx and rolls their windows."""
    for i, (f, p) in enumerate(zip(self.fingers, parts)):
      rngs = [self._rngs[f"sensor{i}"][e] for e in idx]
      window, k = self._windows[i], self.frames_per_step[i]
      if f.is_optical:
        frames = self._optical_frames(i, st, par, idx, rngs)[:, None]
      else:
        every = self.substeps // k
        records = p["records"][every - 1::every]
        pressure = np.stack([r[0] for r in records])                       # [S', K, E]
        stretch = np.stack([np.stack([r[1], r[2]], -1) for r in records])  # [S', K, E, 2]
        response = np.stack([f.stream.response(
            np.ascontiguousarray(pressure[:, :c, j]), np.ascontiguousarray(stretch[:, :c, j]) * par.kt_eff[i][j],
            p["cells"][:c, j]) for j, c in enumerate(p["count"])])
        frames = f.stream.frames(self._taxel_states[i], idx, response, rngs)
      window[idx, :-k] = window[idx, k:]
      window[idx, -k:] = frames

  def _optical_frames(self, finger: int, st: GraspState, par: EpisodeParams, idx: np.ndarray,
                      rngs: list) -> np.ndarray:
    """uint8 [E, H, W, 3] this step's frame of optical fingertip `finger` for episodes idx.

    The gel's appearance (Taxim's image, before markers and camera noise) is re-rendered only
    for episodes whose object moved on this pad, or pressed in or out, by more than
    `RENDER_TOLERANCE_MM` since their last render (10 um, a twentieth of a pixel at 72 x 96); the
    markers, which show the gel's shear, and the noise are drawn afresh every frame. Measured at
    72 x 96: pressing a sphere or a rod 10 um deeper changes Taxim's image by 0.3-0.6 8-bit levels
    on average (gsmini; 0.05-0.1 gelsight), below the camera noise (std 1.5-2); Taxim's own
    gradient bins flip a few pixels by ~11 levels for any change, even 2 um.
    """
    f, rend = self.fingers[finger], self.fingers[finger].renderer
    h, w = f.frame_shape[:2]
    depth = np.where(st.gripping, st.depth[:, finger], FREE_HEIGHT_MM)
    key = np.concatenate([st.centre[:, finger], st.angle[:, finger, None] * f.pad.width_mm / 2, depth[:, None]], 1)
    cached = self._render_key[finger][idx]
    stale = ~(np.abs(key - cached).max(axis=1) <= RENDER_TOLERANCE_MM) | (rend.model.appearance != "taxim")
    shift = np.stack([f.stretch_field(st.sx[finger][:, j], st.sy[finger][:, j]) for j in range(len(idx))])
    redo = np.flatnonzero(stale)
    if redo.size:
      heights = self._heights(finger, st.centre[redo, finger], st.angle[redo, finger], idx[redo], f.render_x,
                              f.render_y).T.reshape(len(redo), h, w)
      d = depth[redo][:, None, None]
      gap = heights + rend.dome[None] - d  # < 0 where the object presses into the gel
      hm = np.where(gap < 0, par.share[finger][redo, None, None] * gap - rend.dome[None], heights - d)
      image = rend.appearance(hm.astype(np.float32), shift[redo], (gap < 0).any(axis=(1, 2)))
      self._render_image[finger][idx[redo]] = image
      self._render_key[finger][idx[redo]] = key[redo]
    return rend.finish(self._render_image[finger][idx], shift, rngs)

  def _measure(self, st: GraspState, par: EpisodeParams, idx: np.ndarray, parts: list[dict]) -> None:
    """qpos and the fingertips' wrenches (with the F/T noise of the dataset's rig) of episodes idx."""
    aperture = par.width + 2 * st.opening - st.depth.sum(axis=1)
    self._qpos[idx] = np.stack([aperture, st.wrist_z, st.wrist_angle], -1)
    noise = np.stack([self._rngs["ft"][e].normal(0.0, 1.0, size=(2, 6)) for e in idx]) * np.asarray(
        sim_episodes.FT_NOISE)
    for i, (f, p) in enumerate(zip(self.fingers, parts)):
      qx, qy = p["sx"] * par.kt_eff[i], p["sy"] * par.kt_eff[i]
      self._wrench[idx, i] = grasp.wrench(p["pressure"], qx, qy, p["x"], p["y"], f.pad.cell_area) + noise[:, i]

  def _observation(self) -> dict:
    return {"qpos": self._qpos.copy(), "wrench": self._wrench.copy(),
            "tactile": tuple(None if w is None else w.copy() for w in self._windows),
            "reference": tuple(None if r is None else r.copy() for r in self._references)}

  def _info(self) -> dict:
    """Outcomes, and privileged diagnostics (not observations)."""
    st = self._state
    return {"outcome": np.array(tasks.OUTCOMES)[st.outcome], "steps": st.steps.copy(),
            "slide_mm": st.slide.copy(), "max_slide_mm": st.max_slide.copy(), "peak_grip_n": st.peak_grip.copy(),
            "object_height_mm": st.obj_z.copy(), "load_n": st.load.copy(),
            "slip_fraction": st.slip_fraction.copy(), "grip_n": st.grip.copy()}


def make(task: str, num_envs: int, fingertips=DEFAULT_FINGERTIPS, **kwargs) -> GripperEnv:
  """A `GripperEnv`; kwargs: optical_shape (H, W) of optical frames, render (False: no tactile)."""
  return GripperEnv(task, num_envs, fingertips, **kwargs)
