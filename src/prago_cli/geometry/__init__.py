"""Small numpy geometry helpers shared by the stages (rotations, rigid transforms, alignment)."""
