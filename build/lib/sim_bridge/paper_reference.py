"""The paper's published MSE figures (Akhtar et al. 2024, Tables 3 and 4; spec §7).

The paper scores the error of its ESTIMATED state (eq. 43). ``PAPER[scenario][column]`` →
{axis: mse}; ``COUNTERPART`` maps our controllers to the paper's column to compare with.
Table 3 has no PID column and Tables 3–4 have no single-layer column outside the nominal
case: where the paper has no number, the table shows none.
"""

from __future__ import annotations

#: column key → how the paper labels it
COLUMN_LABELS = {
    "proposed": "MLNN + NDI-FTSMC (proposed)",
    "single_layer_nn": "single-hidden-layer NN observer, ANNESO [39]",
    "adaptive_pid": "adaptive PID [44]",
}

PAPER: dict[str, dict[str, dict[str, float]]] = {
    # Table 3: nominal (no noise, no wind, exact parameters)
    "nominal": {
        "proposed": {"x": 3.3e-6, "y": 2.5e-6, "z": 2.01e-6, "phi": 1.3e-5, "theta": 2.13e-5, "psi": 3.4e-5},
        "single_layer_nn": {"x": 6.2e-6, "y": 4.3e-6, "z": 3.3e-6, "phi": 3.9e-5, "theta": 4.4e-5, "psi": 5.1e-5},
    },
    # Table 4: noise, wind and parameter variation
    "case_a": {
        "proposed": {"x": 2.5e-5, "y": 1.63e-5, "z": 1.1e-5, "phi": 8.3e-5, "theta": 9.13e-5, "psi": 2.35e-4},
    },
    "case_b": {
        "proposed": {"x": 6.1e-5, "y": 5.7e-5, "z": 2.9e-5, "phi": 2.3e-4, "theta": 3.5e-4, "psi": 4.2e-4},
    },
    "case_c": {
        "proposed": {"x": 3.1e-4, "y": 2.4e-4, "z": 2.1e-4, "phi": 5.2e-4, "theta": 9.8e-3, "psi": 6.7e-4},
        "adaptive_pid": {"x": 4.9e-3, "y": 3.8e-3, "z": 8.3e-3, "phi": 7.3e-3, "theta": 4.13e-2, "psi": 3.4e-3},
    },
}

#: our controller → the paper's column it stands for
COUNTERPART = {
    "ndi_ftsmc": "proposed",
    "ndi_ftsmc_slnn": "single_layer_nn",
    "cascaded_pid": "adaptive_pid",
}

TABLE_OF_SCENARIO = {"nominal": "Table 3", "case_a": "Table 4 Case A", "case_b": "Table 4 Case B",
                     "case_c": "Table 4 Case C"}


def paper_numbers(scenario: str, controller: str) -> tuple[dict[str, float] | None, str | None]:
    """(the paper's {axis: mse}, its label) for our ``controller`` on ``scenario``, or (None, None)."""
    col = COUNTERPART.get(controller)
    row = PAPER.get(scenario, {})
    if col is None or col not in row:
        return None, None
    return dict(row[col]), f"{TABLE_OF_SCENARIO[scenario]}, {COLUMN_LABELS[col]}"
