"""CMAE: the learner (`learner`), its goal choice and goal reward (`goals`) and SimHash counts (`simhash`)."""
