"""Offline pre-training of the observer networks on simulated flights (needs torch: the
``train`` extra) and replays of flights through an observer. It flies the simulator, so it
lives on the simulator's side of the layer line; the trainer itself
(companion.estimation.training) and the run-time network stay with the flight stack."""
