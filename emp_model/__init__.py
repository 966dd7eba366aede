"""emp_model: the EMP model (EMP-M and EMP-D), its features and loader, losses, metrics, training, export."""
