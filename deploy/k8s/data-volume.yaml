# Bundles, tile logs and outputs: one folder every server mounts (only the store's owner
# writes to it). ReadWriteMany: NFS, CephFS, EFS, Filestore, Azure Files and the like.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: tessera-data
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 100Gi
