# Stage 8 of the shipped catre_synth_256 (docs/experiments/training.md): stage 6 fine-tuned so that a pose that is
# already right stays right. Started at the truth, the stage-6 network walked 0.5-0.6 degrees further
# away with every iteration (scripts/fixed_point_probe.py): some inits now sit exactly at the truth
# (zero rotation / translation noise levels) and the point-matching loss, whose gradient does not
# vanish at small rotations as L_R's does, weighs 3x. Otherwise stage 6's data, masks and size noise.
# catre train synth_cpu_converge --max-minutes 44  (stopped at step 1,443 of 1,500: lr already ~0)
model:
  name: catre_256
  init: runs/stage6/model_final.pt  # stage 6 (catre train synth_cpu_size --out runs/stage6)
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
  val: null
  prior: bundled
  workers: 1
  mask_noise: {clean: 0.4, maskrcnn: 0.4, harsh: 0.2}
noise:
  rot_std_deg: [20, 10, 5, 2.5, 1.25, 0]  # 0: one sample in six starts at the true rotation
  trans_std: [0.02, 0.01, 0.005, 0]  # 0: one in four at the true translation
  size_rel_std: [0.2, 0.1, 0.05]
optim:
  batch_size: 16
  max_steps: 1500
  anneal_point: 0.5
  iters: 4
  iters_warmup_epochs: 0
  lr: 5.0e-5
  warmup_iters: 10
  loss_weights: {pm: 3.0}  # L_pm x 3: the rotation's only gradient that does not vanish near 0
  precision: bf16
  seed: 8
log:
  out_dir: runs/stage8
  checkpoint_every_steps: 200
  checkpoint_every_minutes: 5
  val_every_steps: 100000
  log_every_steps: 20
