"""Tests of CPIG: consistency policy, diffusion variants, intention learner, losses, learner steps,
mechanisms and learning."""
