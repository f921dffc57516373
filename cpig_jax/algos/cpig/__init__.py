"""CPIG: the learner (`learner`) and its parts, the consistency policy (`consistency`), the diffusion
policies of CPIG-DM / CPIG-DPM (`diffusion`), the policy wrappers and candidate choice (`policies`), the
intention learner (`intention`) and CPIG's losses (`losses`)."""
