r"""Train and evaluate tactile policies on a simulated task (the paper's Q4 table).

  python -m experiments.policy --task lift --obs qpos,wrench,htt,random --backbone runs/htt_cpu/backbone \
      --demos 50 --seeds 3 --rollouts 50 --out runs/policy_lift
  python -m experiments.policy --task align --obs htt --backbone runs/htt_cpu/backbone \
      --fingertips gelsight,xela --encoder_for gelsight=gsmini --out runs/policy_align_gelsight

Writes OUT/result.json, OUT/result.md and OUT/strips/<condition>.png; OUT/runs/ keeps every
finished (condition, seed), so rerunning the command resumes.
"""

import os

from absl import flags

flags.DEFINE_string("task", None, "environment task (data_pipelines.envs.TASKS), e.g. lift", required=True)
flags.DEFINE_string("obs", "qpos,wrench,htt,random",
                    "observation conditions, comma-separated: qpos, wrench (qpos + 6-D wrench per fingertip), "
                    "htt (qpos + frozen backbone embeddings), random (qpos + random-init embeddings)")
flags.DEFINE_string("backbone", None, "exported backbone directory (needed by --obs htt and random)")
flags.DEFINE_string("out", None, "output directory", required=True)
flags.DEFINE_integer("demos", 50, "expert demonstrations to record (or load from the cache)")
flags.DEFINE_integer("demo_seed", 0, "seed of the expert demonstrations")
flags.DEFINE_string("demo_cache", None, "demonstration file to load or write (default OUT/demos/...)")
flags.DEFINE_integer("seeds", 3, "policies per condition (seeds 0 .. seeds-1)")
flags.DEFINE_integer("rollouts", 50, "evaluation episodes per policy, run as one batch")
flags.DEFINE_integer("steps", 1000, "behaviour-cloning steps per policy")
flags.DEFINE_integer("batch_size", 64, "frames per training step")
flags.DEFINE_float("lr", 3e-4, "peak learning rate (AdamW)")
flags.DEFINE_integer("chunk", 10, "actions predicted per step (K; 10 = 0.5 s at 20 Hz)")
flags.DEFINE_float("ensemble_m", 0.01, "temporal ensembling: weights exp(-m i), i = 0 the oldest prediction")
flags.DEFINE_integer("dim", 64, "policy transformer width")
flags.DEFINE_integer("encoder_depth", 2, "policy transformer blocks over the observation tokens")
flags.DEFINE_integer("decoder_depth", 1, "policy decoder blocks (the K action queries)")
flags.DEFINE_string("fingertips", "gsmini,xela", "the two fingertip sensors, comma-separated")
flags.DEFINE_multi_string("encoder_for", [],
                          "SENSOR=ENCODER: embed a fingertip sensor the backbone lacks with another sensor's "
                          "encoder zero-shot, e.g. gelsight=gsmini (repeatable)")
flags.DEFINE_enum("embedding", "spatial", ["tokens", "spatial", "pooled"],
                  "tactile input per fingertip: every trunk token of its window, their mean over time per "
                  "position on the sensor, or their mean")
flags.DEFINE_integer("random_init_seed", 0, "initialisation seed of the random-weights embeddings")


def main(argv):
  del argv
  f = flags.FLAGS
  from experiments.runtime import console
  console.configure("policy", os.path.join(f.out, "logs"))
  from experiments.policy import data
  from experiments.policy.act import PolicyConfig
  from experiments.policy.run import RunConfig, run_policy
  from experiments.policy.train import TrainConfig
  cfg = RunConfig(
      task=f.task, conditions=data.parse_conditions(f.obs), backbone=f.backbone, demos=f.demos,
      demo_seed=f.demo_seed, seeds=f.seeds, rollouts=f.rollouts,
      fingertips=tuple(s.strip() for s in f.fingertips.split(",") if s.strip()),
      encoder_for=tuple(sorted(data.parse_encoder_for(f.encoder_for).items())),
      embedding=f.embedding, random_init_seed=f.random_init_seed, ensemble_m=f.ensemble_m,
      policy=PolicyConfig(chunk=f.chunk, dim=f.dim, encoder_depth=f.encoder_depth, decoder_depth=f.decoder_depth),
      train=TrainConfig(steps=f.steps, batch_size=f.batch_size, lr=f.lr), demo_cache=f.demo_cache)
  run_policy(cfg, f.out)


if __name__ == "__main__":
  from experiments.runtime.allocator import use_tcmalloc
  use_tcmalloc()  # where the machine has it (experiments/runtime/allocator.py)
  from experiments.runtime import console
  console.run(main)
