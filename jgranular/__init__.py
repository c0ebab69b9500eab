"""jgranular: a differentiable JAX simulator of one-dimensional granular flow with memory
effects (Perrin & Westdickenberg).

>>> import jgranular as jg
>>> traj = jg.simulate(jg.two_blocks(200), jg.SwitchingForce(0.5, 1.0), 3.0, 0.01)
"""

from . import exact as exact
from ._ensemble import batch_mesh as batch_mesh
from ._ensemble import ensemble as ensemble
from ._adhesion import Adhesion as Adhesion
from ._forces import Force as Force
from ._forces import FunctionForce as FunctionForce
from ._forces import SwitchingForce as SwitchingForce
from ._forces import ZeroForce as ZeroForce
from ._lagrangian import Lagrangian as Lagrangian
from ._lubrication import Lubrication as Lubrication
from ._memory import MemoryModel as MemoryModel
from ._observables import EulerianFields as EulerianFields
from ._observables import eulerian as eulerian
from ._observables import momentum as momentum
from ._projection import isotonic_regression as isotonic_regression
from ._projection import project as project
from ._scene import Scene as Scene
from ._scene import from_density as from_density
from ._scene import heterogeneous as heterogeneous
from ._scene import two_blocks as two_blocks
from ._trajectory import Trajectory as Trajectory
from ._simulate import simulate as simulate
from .inverse import FitResult as FitResult
from .inverse import fit as fit
from .inverse import loss_landscape as loss_landscape

__version__ = "0.1.0"
