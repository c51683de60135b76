"""What the loop acts on: the paper's abstract robot and tracker; later, digital twins."""
