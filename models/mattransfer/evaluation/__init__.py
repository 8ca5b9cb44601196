"""Evaluation: quality of the service's results and of a trained prior, the prior's report, the
benchmark's PyTorch side and the example material. May import `training` and `bundle`."""
