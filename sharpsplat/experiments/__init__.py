"""The paper's experiment: 3DGS (λ_edge = 0) against SharpSplat trained alike, over seeds and
λ_edge values, scored and written up (docs/evaluation.md).

Modules:
    compare      CompareConfig, compare(): edge cache, one training run per method and seed, eval
    seed_stats   means ± std over seeds, per-seed differences, Welch's t-test, verdicts
    rows         ReportRow and the number formats shared by the tables
    report       the Markdown / CSV / HTML report and its figures
    cli_compare  the `sharpsplat compare` verb
    cli_demo     the `sharpsplat demo` verb (the town, then compare)
"""
