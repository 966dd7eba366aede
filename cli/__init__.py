"""The `emp` command line: thin Typer commands over emp_data, adapters and emp_model."""
