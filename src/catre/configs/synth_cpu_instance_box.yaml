# The box-corner prior variant of the instance-level model (catre_instance_256_box: the 8
# corners of the object's tight box as the prior). Same data and recipe as
# synth_cpu_instance.yaml, shorter. The unseen-category study trains it on one group of shapes
# only, e.g. `catre train synth_cpu_instance_box data.include_categories=[can,bottle] --out ...`
# (docs/experiments/instance_level.md).
model:
  name: catre_instance_256_box
  init: src/catre/assets/weights/catre_synth_256.pt
data:
  train:
    root: data/synth/train_heldout6
    synth:
      scenes: 1000
      frames: 2
      seed: 11
      models: [../shared/data/nocs/real_train_spd.pkl]
      abs_scale: ../shared/data/nocs/abs_scale_real_train.pkl
      exclude_models: [bottle_starbuck_norm, bowl_chinese_blue_norm, camera_anastasia_norm,
                       can_porridge_norm, laptop_air_1_norm, mug_vignesh_norm]
      model_prob: 0.3
      workers: 2
  prior: instance
  workers: 1
  mask_noise: {clean: 0.4, maskrcnn: 0.4, harsh: 0.2}
noise:
  rot_std_deg: [20, 10, 5, 2.5]
  trans_std: [0.03, 0.015, 0.0075]
  max_rot_deg: 45
optim:
  batch_size: 16
  max_steps: 800
  anneal_point: 0.6
  iters: 4
  iters_warmup_epochs: 0
  lr: 1.0e-4
  warmup_iters: 20
  precision: bf16
  seed: 5
log:
  out_dir: runs/synth_cpu_instance_box
  checkpoint_every_steps: 200
  checkpoint_every_minutes: 5
  val_every_steps: 100000
  log_every_steps: 20
