"""Training data: trajectory generation (processes, Ray), the HDF5 format, pair datasets.

Import the submodules directly: `data.generate` needs the simulator (MuJoCo), while
`data.dataset` and `data.format` only need h5py/numpy (and torch for the Dataset classes), so
training machines can read datasets without the simulator.
"""
