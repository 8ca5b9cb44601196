# hadolint settings for deploy/Dockerfile (tests/deploy runs it with this file).
failure-threshold: info
ignored:
  # Debian replaces package versions with its security updates, so pinned apt versions break the
  # build; the base image tag fixes the release.
  - DL3008
