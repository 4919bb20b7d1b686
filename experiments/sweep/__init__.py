"""Many runs: `zenform sweep` over seeds, locally or on a Dask cluster; their success rates."""
