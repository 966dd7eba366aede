"""emp_data: the scenario schema, the zarr store (`emp_data.storage`, public names in `emp_data.store`),
datasets and the registry, transforms, SQL and statistics.

emp_data knows nothing of any source format (that is emp_adapters) and nothing of the model: the torch
dataset and loader are emp_model's (`emp_model.dataset`, `emp_model.datamodule`).
"""

__version__ = "0.1.0"
