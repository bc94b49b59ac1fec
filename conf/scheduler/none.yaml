# A fixed learning rate: optim.lr throughout (the paper's).
name: none
