"""bindgen: simulation data generation and curriculum engine for BIND policies.

Heavy optional parts (rerun, the renderer, torch) are imported lazily by the modules that
need them, so `import bindgen` stays fast and works on a machine without rerun.

What lives where, in pipeline order: `types` (shapes and units of every record), `randomize` (episode
parameters: objects, cameras, timing), `expert` (the scripted plan), `ik` (one interface and settings type; mink
in `ik.mink`, Warp in `ik.warp`), `mjsim` (MuJoCo model helpers) and `sim` (batched mujoco-warp simulation and
rendering), `predicates` (stage scoring), `generate` (the pipeline), `dataset` (a package: format, schema,
stats, frames, writer, reader) / `features` (LeRobot-format output), `viz` (rerun).
Around them: `cli` (the command table) and `options` (its parsers, shared with the policy commands),
`preflight` (checks before any simulation), `outdir` (output directories, atomic files, JSON), `procs`
(worker lifetimes), `warp_runtime`, `camera` / `rotation` (geometry), `errors`. Nothing here imports
`policy`; the policy's commands are named in `cli.COMMANDS` and imported only when run.
"""

__version__ = "0.1.0"
