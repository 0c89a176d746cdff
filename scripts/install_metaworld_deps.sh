#!/bin/sh
# Debian packages for forediff's optional MetaWorld tasks: MuJoCo 2.2.2 and EGL with Mesa's software
# renderer (offscreen rendering without a display). Run as root (or with sudo).
set -e
apt-get update
apt-get install -y --no-install-recommends \
  libmujoco-dev \
  libegl-dev libegl1 libegl-mesa0 libgl1-mesa-dri libgles2
