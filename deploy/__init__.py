"""Deployment: the local cluster supervisor and launch helpers."""
