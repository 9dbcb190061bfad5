"""Drop-in adapters with the call signatures of other projects' CUDA ops."""
