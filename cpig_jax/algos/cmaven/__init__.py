"""CMAVEN: the learner (`learner`), its cross-entropy action maximiser (`cem`) and QMIX mixer (`mixing`)."""
