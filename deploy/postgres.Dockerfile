# PostgreSQL from Debian's own packages (15, bookworm's), for a machine that cannot pull
# postgres:16: the `db` service of deploy/compose.no-registry.yml. It takes the same variables as
# the official image does for this project (POSTGRES_USER, POSTGRES_PASSWORD, POSTGRES_DB) and
# PGPORT for the port; the data directory is /var/lib/postgresql/data, made on the first start.
ARG DEBIAN_IMAGE=rlhf-debian:bookworm
FROM ${DEBIAN_IMAGE}
# No cluster at install time: the entrypoint makes one in the volume.
RUN mkdir -p /etc/postgresql-common/createcluster.d \
 && echo "create_main_cluster = false" > /etc/postgresql-common/createcluster.d/no-main.conf \
 && apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends postgresql-15 \
 && rm -rf /var/lib/apt/lists/* \
 && mkdir -p /var/lib/postgresql/data /var/run/postgresql \
 && chown -R postgres:postgres /var/lib/postgresql /var/run/postgresql
COPY postgres-entrypoint.sh /usr/local/bin/postgres-entrypoint.sh
ENV PATH=/usr/lib/postgresql/15/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
    PGDATA=/var/lib/postgresql/data \
    PGPORT=5432
USER postgres
ENTRYPOINT ["/usr/local/bin/postgres-entrypoint.sh"]
CMD ["postgres"]
