# The real-image training corpus (docs/corpus.md):
#   python -m gluestick_loc.training.corpus build --out outputs/corpus   (this file is the default --config)
# Debian bookworm packages; each image's licence is recorded in the manifest.
packages:
  - mate-backgrounds             # nature photos (macro plants, water, wood)
  - plasma-workspace-wallpapers  # landscapes, a jetty, wood; some digital art
  - stellarium-data              # panorama strips of real places
  - ufoai-textures               # photographed building, street, furniture and material textures
include:                         # shell patterns on the paths inside a package (absent: every image)
  mate-backgrounds: ["usr/share/backgrounds/mate/nature/*"]
  plasma-workspace-wallpapers: ["usr/share/wallpapers/*"]
  stellarium-data: ["usr/share/stellarium/landscapes/*"]
exclude:                         # left out: normal, specular, glow, fog and light maps are not photographs
  ufoai-textures: ["*_nm.*", "*_sm.*", "*_gm.*"]
  stellarium-data: ["*fog*", "*illum*", "*-lgt.*"]
cache: outputs/debcache          # where the .deb files are fetched (apt-get download)
max_side: 1024                   # longest side of a written image (px)
min_side: 256                    # smaller source images are dropped
flat_std: 4.0                    # grey-level std below which an image is dropped as flat
hamming: 6                       # near-duplicate threshold (bits of the 64-bit DCT hash)
jpeg_quality: 95
