"""Argoverse 1 and 2 motion forecasting: `av1` (CSV sequences + city vector-map XML) and `av2` (scenario
parquet + map JSON), each a converter over the shared import loop (emp_adapters.import_loop)."""
