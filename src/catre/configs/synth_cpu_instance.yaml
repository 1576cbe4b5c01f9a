# The shipped instance-level model (catre_instance_256: N_o = 256, 128 FPS model points as the
# prior, no size; the paper's supplementary). Trained on the objects of the stage-6 training
# scenes (procedural shapes of the six NOCS categories plus 12 REAL275 training instances; the
# six held-out ones excluded), each object's own model points as its prior, detector-like masks,
# PoseCNN-like init errors. The encoder and Rot-Head start from the category-level release
# (model.init; checkpoint.transfer_weights adapts conv_p and the head's first layer).
model:
  name: catre_instance_256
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
  val:
    root: data/synth/val
    max_objects: 256
    synth: {scenes: 40, frames: 2, seed: 9001, workers: 2}
  prior: instance
  workers: 1
  mask_noise: {clean: 0.4, maskrcnn: 0.4, harsh: 0.2}
noise:
  rot_std_deg: [20, 10, 5, 2.5]
  trans_std: [0.03, 0.015, 0.0075]
  max_rot_deg: 45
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
  out_dir: runs/synth_cpu_instance
  checkpoint_every_steps: 200
  checkpoint_every_minutes: 5
  val_every_steps: 1000
  log_every_steps: 20
