"""The replay service: a bounded TorchRL buffer served over Zenoh."""
