"""Hardware-in-the-loop fakes: the plant (the simulated vehicle), a fake flight controller and a
fake servomotor that speak the real protocols."""
