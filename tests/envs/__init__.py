"""Tests of the environments: MPE and multi-agent MuJoCo against their references (mpe2,
Gymnasium-Robotics, MuJoCo's C stepping), and the env options."""
