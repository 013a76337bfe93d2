"""Per-vehicle CO2 emission models behind one small interface.

The simulation calls ``model(inputs)`` once per step with every vehicle in the network at once and
expects grams of CO2 emitted during that step, one per vehicle (float64 numpy). The default is
IntersectionZoo's NeuralMOVES (:mod:`~mrmel_sb3.ecodriving.neuralmoves`), each vehicle with its own MOVES
type, the benchmark's metric. :class:`SumoEmissionModel` (``"sumo"``) uses SUMO's own model chosen by each
vType's ``emissionClass`` (HBEFA 4, grade-aware: SUMO uses the lane slope), read through libsumo's
``VAR_CO2EMISSION`` (mg/s) and multiplied by the step length. Battery-electric vehicles emit zero
tailpipe CO2 whatever their emission class.

A user model (for example a MOVES surrogate) is any :class:`EmissionModel` subclass, or a plain
function wrapped in :class:`FunctionEmissionModel`:

.. code-block:: python

    def my_model(x: EmissionInputs) -> np.ndarray:
        return 0.1 * x.step_length * (1.0 + x.speed + 5.0 * np.maximum(x.acceleration, 0.0))

    env = EcoDrivingVecEnv(scenarios, emission_model=FunctionEmissionModel(my_model))
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


@dataclass
class EmissionInputs:
    """What an emission model may use, one entry per vehicle (all arrays have the same length).

    :param speed: speed, m/s
    :param acceleration: realised acceleration over the step, m/s²
    :param grade: road grade (rise / run) of the vehicle's lane
    :param temperature: air temperature, °C (scenario-wide, broadcast)
    :param humidity: relative humidity, % (scenario-wide, broadcast)
    :param electric: True for battery-electric vehicles
    :param vehicle_class: vehicle class names (object array of str)
    :param fuel: fuel names (object array of str)
    :param age: vehicle age, years
    :param emission_class: SUMO emission class names (object array of str)
    :param step_length: simulation step, s
    :param sumo_co2: SUMO's CO2 emission rate in mg/s, when the model asked for it (else ``None``)
    :param source_type: MOVES source type of each vehicle (21, 31, 32, 42; 0 where the vehicle has none and the
        model derives it from the vehicle class), ``None`` when no vehicle has one
    """

    speed: np.ndarray
    acceleration: np.ndarray
    grade: np.ndarray
    temperature: np.ndarray
    humidity: np.ndarray
    electric: np.ndarray
    vehicle_class: np.ndarray
    fuel: np.ndarray
    age: np.ndarray
    emission_class: np.ndarray
    step_length: float
    sumo_co2: np.ndarray | None = None
    source_type: np.ndarray | None = None


class EmissionModel(ABC):
    """Base class of emission models.

    Set ``uses_sumo_co2 = True`` to receive SUMO's CO2 rate in ``inputs.sumo_co2`` (the simulation
    then subscribes to it; otherwise it does not, which saves time).
    """

    name: str = "emission_model"
    uses_sumo_co2: bool = False

    @abstractmethod
    def __call__(self, inputs: EmissionInputs) -> np.ndarray:
        """Grams of CO2 emitted during the step, shape ``(n_vehicles,)``.

        :param inputs: the vehicles' state
        """

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class SumoEmissionModel(EmissionModel):
    """SUMO's emission model of each vType (``emissionClass``), zero for electric vehicles."""

    name = "sumo"
    uses_sumo_co2 = True

    def __call__(self, inputs: EmissionInputs) -> np.ndarray:
        if inputs.sumo_co2 is None:
            raise ValueError(
                "SumoEmissionModel: inputs.sumo_co2 is None; the simulation must subscribe VAR_CO2EMISSION"
            )
        grams = np.asarray(inputs.sumo_co2, dtype=np.float64) * (inputs.step_length / 1000.0)
        return np.where(np.asarray(inputs.electric, dtype=bool), 0.0, grams)


class FunctionEmissionModel(EmissionModel):
    """Wrap a vectorised function ``fn(inputs) -> grams per step`` as an emission model.

    Electric vehicles are forced to zero unless ``electric_zero=False``.

    :param fn: the function
    :param name: name used in logs
    :param uses_sumo_co2: whether ``fn`` needs ``inputs.sumo_co2``
    :param electric_zero: force zero for electric vehicles
    """

    def __init__(
        self,
        fn: Callable[[EmissionInputs], np.ndarray],
        name: str = "function",
        uses_sumo_co2: bool = False,
        electric_zero: bool = True,
    ) -> None:
        if not callable(fn):
            raise ValueError(f"FunctionEmissionModel: fn={fn!r} is invalid; must be callable")
        self.fn = fn
        self.name = name
        self.uses_sumo_co2 = bool(uses_sumo_co2)
        self.electric_zero = bool(electric_zero)

    def __call__(self, inputs: EmissionInputs) -> np.ndarray:
        grams = np.asarray(self.fn(inputs), dtype=np.float64)
        if grams.shape != np.shape(inputs.speed):
            raise ValueError(
                f"emission model {self.name!r} returned shape {grams.shape}; expected {np.shape(inputs.speed)}"
            )
        if self.electric_zero:
            grams = np.where(np.asarray(inputs.electric, dtype=bool), 0.0, grams)
        return grams

    def __repr__(self) -> str:
        return f"FunctionEmissionModel(name={self.name!r})"


#: Emission models selectable by name: IntersectionZoo's NeuralMOVES surrogates with each vehicle's own MOVES
#: type (the benchmark's and the MRMEL paper's metric, :mod:`mrmel_sb3.ecodriving.neuralmoves`, the default) and
#: SUMO's (HBEFA4 by the vTypes' classes).
EMISSION_MODEL_NAMES: tuple[str, ...] = ("neuralmoves", "sumo")
