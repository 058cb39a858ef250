# The paper's parameters (RemixFusion, section 5 and the appendix): the dataclass defaults.
