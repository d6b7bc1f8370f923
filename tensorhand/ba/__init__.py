"""Bundle adjustment of camera extrinsics, marker sizes and poses (SPEC §7).

JAX + optimistix, float64: importing this package turns on
``jax_enable_x64`` before any JAX array is made.

=====================  ====================================================
``model``              OpenCV projection with distortion, SO(3) exp, robust loss
``problem``            state (``theta`` cameras, ``xi`` object poses), residuals
``linearize``          per-observation errors and analytic Jacobians
``inner``              batched inner LM on the object poses (dense blocks for plug-ins)
``solver``             variable-projection LM: reduced camera system, optimistix driver
``priors``             plug-in residuals; the joint-limit prior
``bridge``             torch ↔ JAX through DLPack
``session``            shared by both sessions: rig ↔ state, camera graph, report
``api``                board session: :func:`board_problem`, :func:`refine_board_session`
``hand``               hand session: :func:`hand_problem`, :func:`refine_hand_session`
``verdict``            whether a refinement replaces its start: :func:`~tensorhand.ba.verdict.refinement_verdict`
=====================  ====================================================
"""

import jax

jax.config.update("jax_enable_x64", True)

from .api import board_problem, refine_board_session  # noqa: E402
from .hand import hand_problem, refine_hand_session  # noqa: E402
from .session import BARefinement  # noqa: E402
from .priors import PriorTerm, joint_limit_prior, orient_mat_angles  # noqa: E402

__all__ = ["refine_board_session", "refine_hand_session", "board_problem", "hand_problem", "BARefinement", "PriorTerm", "joint_limit_prior",
           "orient_mat_angles"]
