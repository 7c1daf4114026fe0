# One image for every SIMS service; the service is chosen by the command:
#   docker run sims run msf-arbiter --mode client --connect tcp/router:7457
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
WORKDIR /opt/sims

# dependencies first, from the lock file (hashes checked), so code changes rebuild fast
COPY requirements.lock ./
RUN pip install --require-hashes -r requirements.lock

COPY pyproject.toml README.md ./
COPY sims ./sims
COPY services ./services
COPY bridge_dvrk ./bridge_dvrk
RUN pip install --no-deps . && useradd --system --create-home sims \
    && mkdir -p /var/lib/sims/profiles && chown sims /var/lib/sims/profiles

USER sims
ENTRYPOINT ["sims"]
CMD ["--help"]
