"""Fields from other frameworks: one module per source format, and the loader every command uses.

- :mod:`~hnf_cli.interop.sources`: content detection, frames, :func:`load_source`;
- :mod:`~hnf_cli.interop.tcnn_config`: tiny-cuda-nn JSON configs and flat parameter vectors;
- :mod:`~hnf_cli.interop.instant_ngp`: instant-ngp ``.ingp`` / ``.msgpack`` SDF snapshots;
- :mod:`~hnf_cli.interop.torch_state`: tiny-cuda-nn PyTorch module states, hnf-derivatives checkpoints;
- :mod:`~hnf_cli.interop.exported`: ``torch.export`` programs, TorchScript, ``--field module:function``.
"""
