"""Training of the material prior: the procedural data, the discriminator and the GAN losses,
StyleGAN2 training and the GLO fit, and what they write (checkpoints, sample sheets). Imports
`bundle`, never `evaluation`."""
