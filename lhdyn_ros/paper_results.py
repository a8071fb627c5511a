"""The paper's reported numbers (Tables I-III of Rao et al., IROS 2024), for ``lhdyn sweep-report``.

Datasets: ``pitcn`` (PI-TCN, Saviolo et al.) and ``neurobem`` (Bauersfeld et al.), both real flights.
δv [m²/s²] and δq [rad] (half-angle) over 60-step forecasts on unseen trajectories; ``None`` = no entry.
"""
from __future__ import annotations

DATASETS = ("pitcn", "neurobem")
ENCODERS = ("mlp", "lstm", "gru", "tcn")

#: Table I (decoupled, mean of 3 seeds): (H, U) -> dataset -> encoder -> (δv, δq)
TABLE1_ROWS = ((1, 1), (5, 1), (5, 5), (5, 10), (10, 1), (10, 5), (10, 10), (20, 1), (20, 5), (20, 10))
_T1 = {  # per row: PI-TCN MLP, LSTM, GRU, TCN, then NeuroBEM MLP, LSTM, GRU, TCN; each (δv, δq)
    (1, 1): [(1.325, 0.366), None, None, None, (1.335, 0.334), None, None, None],
    (5, 1): [(0.872, 0.301), (0.326, 0.289), (0.467, 0.278), (0.192, 0.140),
             (0.808, 0.103), (0.489, 0.089), (0.468, 0.083), (0.201, 0.072)],
    (5, 5): [(0.722, 0.289), (0.318, 0.240), (0.426, 0.243), (0.184, 0.112),
             (0.728, 0.098), (0.402, 0.081), (0.442, 0.078), (0.199, 0.066)],
    (5, 10): [(0.532, 0.277), (0.207, 0.202), (0.365, 0.200), (0.180, 0.102),
              (0.688, 0.090), (0.389, 0.079), (0.399, 0.076), (0.188, 0.060)],
    (10, 1): [(0.780, 0.200), (0.210, 0.143), (0.415, 0.156), (0.156, 0.087),
              (0.487, 0.077), (0.281, 0.063), (0.300, 0.665), (0.128, 0.046)],
    (10, 5): [(0.692, 0.160), (0.204, 0.114), (0.388, 0.100), (0.154, 0.064),
              (0.365, 0.056), (0.221, 0.054), (0.278, 0.059), (0.112, 0.036)],
    (10, 10): [(0.546, 0.121), (0.200, 0.091), (0.316, 0.098), (0.132, 0.054),
               (0.307, 0.049), (0.145, 0.050), (0.207, 0.047), (0.094, 0.025)],
    (20, 1): [(0.487, 0.100), (0.155, 0.066), (0.302, 0.082), (0.102, 0.034),
              (0.234, 0.039), (0.101, 0.030), (0.172, 0.036), (0.078, 0.012)],
    (20, 5): [(0.499, 0.098), (0.124, 0.055), (0.263, 0.073), (0.090, 0.023),
              (0.183, 0.030), (0.091, 0.027), (0.125, 0.025), (0.055, 0.007)],
    (20, 10): [(0.357, 0.088), (0.089, 0.048), (0.138, 0.062), (0.062, 0.016),
               (0.125, 0.025), (0.077, 0.011), (0.090, 0.010), (0.042, 0.006)],
}
TABLE1 = {hu: {ds: {enc: cells[4 * i + j] for j, enc in enumerate(ENCODERS)} for i, ds in enumerate(DATASETS)}
          for hu, cells in _T1.items()}

#: The paper's headline factors, TCN H20 U10 over MLP H1 U1: dataset -> (δv, δq)
HEADLINE_FACTORS = {"pitcn": (21, 23), "neurobem": (31, 56)}

#: Table II (TCN, H 20, U 10, mean of 10 seeds): dataset -> rows (trajectory, v_mean, v_max,
#: {predictor: (δv, δq)}), in the paper's order (by mean speed within each dataset, nearly)
PREDICTORS = ("full_state", "multi_head", "decoupled")
_T2 = {
    "pitcn": [
        ("Ellipse_1", 1.21, 1.59, 0.023, 0.034, 0.011, 0.019, 0.007, 0.012),
        ("WarpedEllipse_1", 1.61, 2.44, 0.082, 0.083, 0.016, 0.021, 0.008, 0.014),
        ("Parabola", 2.36, 3.97, 0.112, 0.083, 0.102, 0.051, 0.039, 0.026),
        ("ExtendedLemniscate", 2.44, 4.25, 0.321, 0.104, 0.564, 0.059, 0.122, 0.032),
        ("Lemniscate", 2.46, 4.73, 0.690, 0.089, 0.245, 0.076, 0.050, 0.036),
        ("WarpedEllipse_2", 2.90, 4.88, 0.135, 0.032, 0.107, 0.035, 0.019, 0.010),
        ("TransposedParabola", 2.73, 4.93, 0.431, 0.065, 0.650, 0.069, 0.187, 0.019),
        ("Ellipse_2", 3.27, 5.57, 0.266, 0.034, 0.192, 0.017, 0.030, 0.015),
    ],
    "neurobem": [
        ("Lemniscate", 1.67, 3.51, 0.047, 0.042, 0.102, 0.129, 0.017, 0.004),
        ("Random Points", 2.38, 8.25, 0.182, 0.089, 0.211, 0.101, 0.076, 0.007),
        ("Lemniscate", 3.21, 7.04, 0.199, 0.031, 0.482, 0.015, 0.094, 0.007),
        ("Melon", 3.57, 7.63, 0.543, 0.034, 0.941, 0.028, 0.107, 0.004),
        ("Slanted Circle", 6.92, 10.75, 0.524, 0.029, 1.226, 0.116, 0.140, 0.004),
        ("Linear Oscillation", 7.25, 16.95, 1.545, 0.043, 1.953, 0.078, 0.214, 0.008),
        ("Race Track", 7.64, 13.14, 2.993, 0.092, 3.656, 0.071, 0.697, 0.006),
        ("Melon", 7.74, 13.55, 1.842, 0.101, 2.921, 0.077, 0.091, 0.004),
        ("Slanted Circle", 8.57, 13.32, 0.598, 0.043, 1.206, 0.087, 0.141, 0.002),
        ("Race Track", 9.94, 17.81, 4.434, 0.087, 5.024, 0.107, 0.709, 0.109),
        ("Lemniscate", 12.01, 19.83, 2.563, 0.054, 3.344, 0.106, 0.711, 0.005),
        ("Ellipse", 15.02, 19.20, 6.235, 0.065, 6.813, 0.073, 1.528, 0.024),
    ],
}
TABLE2 = {ds: [(r[0], r[1], r[2], {p: (r[3 + 2 * i], r[4 + 2 * i]) for i, p in enumerate(PREDICTORS)})
               for r in rows] for ds, rows in _T2.items()}

#: Table III (u always an input): input state set -> {"dv"|"dw"|"dq": {dataset: value}} (None: no entry)
TABLE3_ROWS = ("v", "vw", "vq", "w", "wq", "q", "vwq")
_T3 = {  # δv PI-TCN, NeuroBEM; δω PI-TCN, NeuroBEM; δq PI-TCN, NeuroBEM
    "v": (0.102, 0.422, None, None, None, None),
    "vw": (0.072, 0.324, 0.162, 0.414, None, None),
    "vq": (0.014, 0.108, None, None, 0.071, 0.054),
    "w": (None, None, 0.194, 0.554, None, None),
    "wq": (None, None, 0.121, 0.212, 0.061, 0.016),
    "q": (None, None, None, None, 0.086, 0.116),
    "vwq": (0.009, 0.072, 0.008, 0.091, 0.021, 0.006),
}
TABLE3 = {row: {m: {ds: vals[2 * i + j] for j, ds in enumerate(DATASETS)} for i, m in enumerate(("dv", "dw", "dq"))}
          for row, vals in _T3.items()}
