"""jgranular: a differentiable JAX simulator of one-dimensional granular flow with memory
effects (Perrin & Westdickenberg).

The front door: everything public is imported from here (``import jgranular as jg``); the
model is described in ``docs/model.md``, the API reference is built by Sphinx from ``docs/``.

>>> import jgranular as jg
>>> scene, force = jg.two_blocks(20), jg.SwitchingForce(alpha=0.5, t_star=1.0)
>>> traj = jg.simulate(scene, force, 3.0, 0.1)
>>> traj.X.shape
(31, 20)
>>> exact = jg.exact.two_blocks(scene, force, traj.t)
>>> bool(abs(traj.X - exact.X).max() < 1e-5)
True
"""

from . import exact as exact
from ._adhesion import Adhesion as Adhesion
from ._ensemble import batch_mesh as batch_mesh
from ._ensemble import ensemble as ensemble
from ._fit import FitModelResult as FitModelResult
from ._fit import MemoryComparison as MemoryComparison
from ._fit import compare_memory as compare_memory
from ._fit import fit_model as fit_model
from ._forces import Force as Force
from ._forces import FunctionForce as FunctionForce
from ._forces import SwitchingForce as SwitchingForce
from ._forces import ZeroForce as ZeroForce
from ._forces import gravity as gravity
from ._lagrangian import Lagrangian as Lagrangian
from ._lubrication import Lubrication as Lubrication
from ._memory import MemoryModel as MemoryModel
from ._nomemory import NoMemory as NoMemory
from ._observables import EulerianFields as EulerianFields
from ._observables import eulerian as eulerian
from ._observables import momentum as momentum
from ._observations import Density as Density
from ._observations import Positions as Positions
from ._observations import Velocities as Velocities
from ._projection import isotonic_regression as isotonic_regression
from ._projection import project as project
from ._scene import Scene as Scene
from ._scene import column as column
from ._scene import from_density as from_density
from ._scene import heterogeneous as heterogeneous
from ._scene import two_blocks as two_blocks
from ._simulate import simulate as simulate
from ._trajectory import Trajectory as Trajectory
from .inverse import FitResult as FitResult
from .inverse import fit as fit
from .inverse import loss_landscape as loss_landscape

__version__ = "0.1.0"
