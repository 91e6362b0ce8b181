"""Whole jobs over the filter: a run and its results folder (runner), the lab's stages,
Monte Carlo and sweeps (studies, montecarlo, sweep, parallel), the smoothing baseline,
benchmarks and bag export."""
