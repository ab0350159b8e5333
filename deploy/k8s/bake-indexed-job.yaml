# The nightly bake as a Kubernetes Indexed Job (documented; no cluster can be started where
# the project is tested). Each pod bakes one partition: `--partition auto` reads the pod's
# JOB_COMPLETION_INDEX (set by Kubernetes for Indexed Jobs) and MESH2NERF_PARTITIONS, which
# must equal `completions`. All pods write one output folder on a shared volume (ReadWriteMany):
# each scene is committed by an atomic rename under its own lock, temporaries carry host, job
# and pid, so pods never touch each other's work. After the Job completes (or fails), run the
# index step once, e.g. as a second Job:
#   mesh2nerf index --manifest /repo/manifests/shared-real.json --out /data/out
# which writes /data/out/index.json and index-report.json and exits 1 if a scene failed or is
# missing.
#
#   kubectl apply -f deploy/k8s/bake-indexed-job.yaml
#   kubectl wait --for=condition=complete --timeout=6h job/mesh2nerf-bake
apiVersion: batch/v1
kind: Job
metadata:
  name: mesh2nerf-bake
spec:
  completionMode: Indexed
  completions: 8          # the number of partitions: keep MESH2NERF_PARTITIONS equal
  parallelism: 8
  backoffLimitPerIndex: 1 # a failed partition is retried once, the others go on
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: bake
          image: mesh2nerf:latest   # an image with target/bake-only/release/mesh2nerf (make build-bake-only)
          command: ["mesh2nerf", "bake", "--manifest", "/repo/manifests/shared-real.json",
                    "--out", "/data/out", "--partition", "auto", "--threads", "4"]
          env:
            - name: MESH2NERF_PARTITIONS
              value: "8"
            - name: MESH2NERF_DATA_ROOT   # where the meshes are mounted on this cluster
              value: /data/meshes
          resources:
            requests: {cpu: "4", memory: 8Gi}
            limits: {memory: 16Gi}
          volumeMounts:
            - {name: data, mountPath: /data}
            - {name: repo, mountPath: /repo, readOnly: true}
      volumes:
        - name: data
          persistentVolumeClaim: {claimName: mesh2nerf-data}   # ReadWriteMany
        - name: repo
          persistentVolumeClaim: {claimName: mesh2nerf-repo}
