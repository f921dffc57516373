"""Network building blocks used by more than one algorithm: MLPs and initialisers, centralised critics."""
