"""exo: safe and individualized motion planning for upper-limb rehabilitation exoskeletons.

A reference implementation of Chen et al., "Safe and Individualized Motion Planning for
Upper-limb Exoskeleton Robots Using Human Demonstration and Interactive Learning"
(ICRA 2024, arXiv 2309.08178).
"""

__version__ = "0.1.0"
