"""emp_data: the scenario schema, the zarr store, the registry, transforms, statistics and the torch dataset.

emp_data knows nothing of any source format (that is adapters/) and nothing of the model (emp_model/).
"""

__version__ = "0.1.0"
