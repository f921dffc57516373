"""HARL's heterogeneous-agent off-policy learners, HATD3 and HASAC, and their sequential update order."""
