"""The Robotarium (rps) import surface: barrier certificates, controllers and transformations.

Same names, arguments, defaults and (2, N) / (3, N) shapes as rps, vectorised and solved with
OSQP (a solver per robot count, warm-started; docs/performance.md compares it with rps). An rps script
switches by changing its imports:

    # from rps.utilities.barrier_certificates import *
    # from rps.utilities.controllers import *
    # from rps.utilities.transformations import *
    from qrts_swarm.robotarium import (
        create_unicycle_differential_drive_barrier_certificate_with_boundary,
        create_si_position_controller, create_si_to_uni_dynamics, create_si_to_uni_mapping)

Every certificate callable also has `.stats` (calls, solved, skipped_feasible, slack_used, failed).
"""

from qrts_swarm.core.certificates import (
    create_single_integrator_barrier_certificate,
    create_single_integrator_barrier_certificate_with_boundary,
    create_unicycle_barrier_certificate,
    create_unicycle_barrier_certificate_with_boundary,
    create_unicycle_differential_drive_barrier_certificate,
    create_unicycle_differential_drive_barrier_certificate_with_boundary,
)
from qrts_swarm.core.controllers import (
    create_clf_unicycle_position_controller,
    create_si_position_controller,
    create_si_to_uni_dynamics,
    create_si_to_uni_mapping,
    create_uni_to_si_dynamics,
)

__all__ = [
    "create_single_integrator_barrier_certificate",
    "create_single_integrator_barrier_certificate_with_boundary",
    "create_unicycle_barrier_certificate",
    "create_unicycle_barrier_certificate_with_boundary",
    "create_unicycle_differential_drive_barrier_certificate",
    "create_unicycle_differential_drive_barrier_certificate_with_boundary",
    "create_clf_unicycle_position_controller",
    "create_si_position_controller",
    "create_si_to_uni_dynamics",
    "create_si_to_uni_mapping",
    "create_uni_to_si_dynamics",
]
