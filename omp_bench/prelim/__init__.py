"""The paper's preliminary experiments (Sec. 4.2, App. C): gradient starvation of a 2-D velocity vector
(`starvation.py`) and the magnitude response of policies trained on a sum of sines (`spectral.py`)."""
