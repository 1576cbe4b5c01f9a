# Stage 6 of the shipped model (issues: real detector masks, size refinement). Stage 5's data
# (synth_cpu_masks.yaml: scenes without the six held-out REAL275 instances, detector-like masks,
# relative size errors of 5-20 %) plus the TS-Head's size gain (TSHead.set_size_gain: s_init
# enters the head x30, so the head can learn to use it; the saved weights are unchanged in
# meaning), more clean masks in the mix (the shipping rule also guards exact masks) and a
# cosine phase. Fine-tunes the stage-4 release.
model:
  name: catre_256
  init: src/catre/assets/weights/catre_synth_256.pt  # the stage-4 release
  ts_size_gain: 30.0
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
  val:
    root: data/synth/val
    max_objects: 256
    synth: {scenes: 40, frames: 2, seed: 9001, workers: 2}
  prior: bundled
  workers: 1
  mask_noise: {clean: 0.4, maskrcnn: 0.4, harsh: 0.2}
noise:
  rot_std_deg: [20, 10, 5, 2.5, 1.25]
  size_rel_std: [0.2, 0.1, 0.05]
optim:
  batch_size: 16
  max_steps: 2000
  anneal_point: 0.6
  iters: 4
  iters_warmup_epochs: 0
  lr: 1.0e-4
  warmup_iters: 20
  precision: bf16
  seed: 5
log:
  out_dir: runs/synth_cpu_size
  checkpoint_every_steps: 200
  checkpoint_every_minutes: 5
  val_every_steps: 1000
  log_every_steps: 20
