r"""Give a pretrained backbone a sensor it has never seen (paper Q5).

Adaptation (a new encoder + decoder trained with the MAE loss against the frozen trunk):
  python -m experiments.adapt --backbone runs/htt_cpu/backbone --sensor gelsight \
      --data ~/.cache/htt_jax/hpt-sim-small-seed0 --out runs/htt_cpu/backbone_gelsight
Zero-shot (the new sensor reuses an existing encoder as it is):
  python -m experiments.adapt --backbone runs/htt_cpu/backbone --sensor gelsight --data DATA \
      --out runs/htt_cpu/backbone_gelsight_zs --zero_shot_from gsmini

OUT is a backbone directory (probe it with `experiments.probe --backbone OUT`); adaptation also
writes OUT/adaptation/metrics.json (MAE loss curve) and OUT/adaptation/reconstructions.png.
"""


from absl import flags

flags.DEFINE_string("backbone", None, "pretrained backbone directory", required=True)
flags.DEFINE_string("sensor", None, "the new sensor (must be in the store)", required=True)
flags.DEFINE_string("data", None, "HPT store with the sensor's unlabelled windows", required=True)
flags.DEFINE_string("out", None, "new backbone directory to write", required=True)
flags.DEFINE_integer("steps", 400, "adaptation steps")
flags.DEFINE_integer("batch_size", 32, "windows per step")
flags.DEFINE_float("lr", 5e-4, "peak learning rate")
flags.DEFINE_integer("seed", 0, "initialisation and data-order seed")
flags.DEFINE_string("split", "pretrain", "store split whose windows of the sensor are used")
flags.DEFINE_string("init_encoder_from", None, "start the new encoder from this sensor's encoder")
flags.DEFINE_string("zero_shot_from", None, "no training: reuse this sensor's encoder")
flags.DEFINE_enum("zero_shot_norm", "source", ["source", "target"],
                  "zero-shot normalisation: the source sensor's statistics or the store's for --sensor")


def main(argv):
  del argv
  f = flags.FLAGS
  from experiments.runtime import console
  console.configure("adapt", f.out.rstrip("/") + ".logs")  # beside the new backbone
  from experiments.evaluation import adapt
  cfg = adapt.AdaptConfig(steps=f.steps, batch_size=f.batch_size, lr=f.lr, seed=f.seed, split=f.split,
                          init_encoder_from=f.init_encoder_from)
  adapt.run_adapt(f.backbone, f.sensor, f.data, f.out, cfg, zero_shot_from=f.zero_shot_from,
                  zero_shot_norm=f.zero_shot_norm)


if __name__ == "__main__":
  from experiments.runtime.allocator import use_tcmalloc
  use_tcmalloc()  # where the machine has it (experiments/runtime/allocator.py)
  from experiments.runtime import console
  console.run(main)
