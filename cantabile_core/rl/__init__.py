"""Learning: SAC, its fast paths, replay, and the resumable, concurrent trainer.

  sac.py            the SAC mathematics: networks, losses, one update (reads like CleanRL's)
  speed.py          how it is computed: plain, or fused, bf16, sparse and compiled (`LearnerOptions`)
  layers.py         the ensemble MLP and the sparse first layer behind the fast path
  learner_state.py  the learner's resumable state as named, layout-free tensors
  replay.py         the replay buffer, compact in memory and on disk
  hardware.py       what the machine can do, and the settings a run takes from it
  config.py         `TrainConfig`: what a run is, validated
  workers.py        simulation worker processes, and the batch-sampling thread
  run_dir.py        a run's directory: lock, log, state swapped in whole, identity
  train.py          `train(TrainConfig)`: the Trainer that ties them together
"""
