"""Scoring and figures of a flight log (simulated or flown): the paper's eq. 43 MSE, the
observer's rate error, and the paper-style plots. Used by ``companion fly``/``plot`` and by
the simulator's ``sim-bridge evaluate`` alike."""
