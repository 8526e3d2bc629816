"""Surface weathering by gamma-ton tracing (F17 4.2-4.3). :mod:`.params` holds the sources,
ageing rules and tracing settings, :mod:`.gammatons` the particles and their tracing kernel,
:mod:`.deposit` the depositing squares, :mod:`.solver` the solver."""

from decaysim.solvers.weathering.params import AgeingRule, SourceParams, WeatheringParams
from decaysim.solvers.weathering.solver import WeatheringSolver, run_schedule

__all__ = ["AgeingRule", "SourceParams", "WeatheringParams", "WeatheringSolver", "run_schedule"]
