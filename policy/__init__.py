"""sgdapp.policy: SGP point clouds and the SGD diffusion policy (arrays in, arrays out).

Entry points: `make_config` (presets), `observation_cloud` (SGP for one observation),
`build_frames`/`make_samples` + `Trainer` (training), `Policy` (inference).
"""
