# hadolint settings for docker/Dockerfile and docker/Dockerfile.gpu (tests/test_docker.py runs hadolint with
# this file and fails on any remaining finding, style and info included).
failure-threshold: style
ignored:
  # Pin versions in apt-get install: the packages are the README's, unpinned there too; the base image
  # (debian:bookworm-slim) fixes the release, and exact Debian versions vanish from the mirrors with each
  # security update, which would break every rebuild.
  - DL3008
