# Fixed-gap ablation: estimator off, blending as the method; the paper's gaps: gap_steps in {0, 5, 25, 45}.
name: fixed_gap
gap_steps: 25
