"""What the paper's section V claims, per experiment, and its gain sets."""

from __future__ import annotations

EXPERIMENTS = ("fig5", "fig7", "fig8", "fig9", "fig10", "robustness", "combine", "preview")
#: The paper's two gain sets of Fig. 10, diag(0.5, 0.5, 50) "slow" and diag(1.0, 1.0, 300)
#: "fast", in SI: the translational gains read per millimetre (N s/mm -> N s/m), as the cell's
#: default does (read as N s/m they would damp this 1.5 t platform with a ~3000 s time constant).
KD_SLOW = (500.0, 500.0, 50.0)
KD_FAST = (1000.0, 1000.0, 300.0)
PAPER_CLAIMS = {
    "fig5": "already for the very small master motion shown, no feasible solution is found in "
    "the first case [3-joint] ... a high velocity of joint 6 is required",
    "fig7": "The effect of the slave robot feedforward compensation is shown in Fig. 7. The poor "
    "performance in the rotation can be attributed to the velocity saturation limit of "
    "the sixth joint.",
    "fig8": "In Fig. 8 the cases of only feedback and feedforward with feedback are shown. Note "
    "that the first case performs better than the second.",
    "fig9": "the slave motion is perhaps more interesting in the feedforward-feedback case than "
    "in the mere feedback case, as shown in Fig. 9.",
    "fig10": "two examples of energy dissipation are given for parameter sets K_d = diag(1.0, "
    "1.0, 300.0) and K_d = diag(0.5, 0.5, 50.0)",
    "robustness": "Implementation errors may be due to modeling mismatch (parameter uncertainty, "
    "some elasticity in the cables), ... and in the camera time delays.",
    "combine": "(not in the paper: it sums feedforward and feedback; the joint QP keeps the sum "
    "inside the slave's limits)",
    "preview": "(not in the paper: the streamed task is known ahead; a receding-horizon preview, "
    "planned once or re-planned from the measured state, steers the slave ahead where the "
    "per-cycle QP would saturate)",
}
