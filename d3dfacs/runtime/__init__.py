"""How d3dfacs runs: worker pools and their cost model, output folders, the
numba cache folder and the post-install compile."""
