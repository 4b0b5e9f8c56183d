"""Monte Carlo error analysis of the three-FOV head (paper sections 3-4), vectorised and
reproducible from a seed whatever the number of workers.

Modules: :mod:`~hil.montecarlo.engine` (section 3.1's simulation of one chunk of trials),
:mod:`~hil.montecarlo.runner` (chunks, seeds, local or Dask execution, statistics),
:mod:`~hil.montecarlo.paper` (groups I-VI, Tables 2-5 and the paper's numbers),
:mod:`~hil.montecarlo.protocols` (single / reversal / four-position), :mod:`~hil.montecarlo.sweeps`
(error against latitude, limiting magnitude, tilt error and refraction model),
:mod:`~hil.montecarlo.astrogeodetic` (the measured deflection of the vertical: each source's share
per plan), :mod:`~hil.montecarlo.predict` (closed-form predictions the tests compare against),
:mod:`~hil.montecarlo.sky` (the catalogue's apparent places, once), :mod:`~hil.montecarlo.geometry`
and :mod:`~hil.montecarlo.atmosphere` (vectorised frames and refraction).
"""

from hil.montecarlo.engine import MonteCarloError, Readings, Scenario, Trials, simulate_chunk
from hil.montecarlo.protocols import PROTOCOLS
from hil.montecarlo.runner import CHUNK_TRIALS, Stats, run, run_many, stats
from hil.montecarlo.sky import PAPER_UTC, field_sky

__all__ = [
    "CHUNK_TRIALS",
    "MonteCarloError",
    "PAPER_UTC",
    "PROTOCOLS",
    "Readings",
    "Scenario",
    "Stats",
    "Trials",
    "field_sky",
    "run",
    "run_many",
    "simulate_chunk",
    "stats",
]
