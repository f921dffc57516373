"""The training command's entry point (`run`: `python -m cpig_jax.run`, `cpig-run`); `cpig-render` and
`cpig-report` are `cpig_jax.viz.render.main` and `cpig_jax.viz.report.main`."""
