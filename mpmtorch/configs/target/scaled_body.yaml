# The body itself, scaled about its centre by `scale` and moved by `offset`, matched particle to particle (the
# one-to-one target a position loss needs). `region` must be the body's shape, hence the interpolation.
# mpmtorch-morph target=scaled_body target.scale=1.4 loss=position
kind: body
scale: 1.0
offset: [0.0, 0.0]
region: ${scene.body}
