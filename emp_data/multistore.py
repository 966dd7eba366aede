"""Several shard stores read as one: `MultiStore` lives in `emp_data.datasets` (kept importable here)."""

from emp_data.datasets import MultiStore

__all__ = ["MultiStore"]
