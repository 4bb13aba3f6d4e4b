"""How d3dfacs runs: the executor choice and its cost model (parallel), the one
process pool (pool), the one progress bar (progress), output folders (outdir),
the numba cache folder and the post-install compile (cachedir)."""
