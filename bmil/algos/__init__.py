"""The trainer (A2C + GAIL with a belief module) and the paper's variants as its configurations."""
