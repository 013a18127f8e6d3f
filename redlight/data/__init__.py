"""Data: the sample contract, aux targets, the on-disk format, datamodules, the synthetic world and adapters."""
