# An S3-compatible store inside the cluster for checkpoints and reports, when there is no S3
# bucket to use: SeaweedFS (the image `seaweedfs` of deploy/docker/Dockerfile), one pod. It
# creates its identity and the bucket `scipad` from the Secret scipad-s3 that the trainers use:
#   kubectl create secret generic scipad-s3 -n NAMESPACE \
#     --from-literal=AWS_ACCESS_KEY_ID=scipad --from-literal=AWS_SECRET_ACCESS_KEY="$(openssl rand -hex 24)"
#   kubectl apply -n NAMESPACE -f deploy/kubernetes/seaweedfs.yaml
# S3 is http://seaweedfs:8333 in the namespace; the filer (port 8888) serves the bucket's files,
# the evaluation reports included: kubectl port-forward svc/seaweedfs 8888.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: seaweedfs-data
spec:
  accessModes: [ReadWriteOnce]
  resources:
    requests:
      storage: 100Gi
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: seaweedfs
  labels:
    app.kubernetes.io/name: seaweedfs
spec:
  replicas: 1
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/name: seaweedfs
  template:
    metadata:
      labels:
        app.kubernetes.io/name: seaweedfs
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      containers:
        - name: seaweedfs
          image: scipad-seaweedfs:4.48
          args:
            - mini
            - -dir=/home/weed/data
            # Its parts find each other at the pod's address.
            - -ip=$(POD_IP)
            - -ip.bind=0.0.0.0
            - -bucket=scipad
            - -admin.ui=false
            - -webdav=false
            - -s3.port.iceberg=0
            - -s3.port.lance=0
          env:
            - name: POD_IP
              valueFrom:
                fieldRef:
                  fieldPath: status.podIP
          envFrom:
            - secretRef:
                name: scipad-s3
          ports:
            - name: s3
              containerPort: 8333
            - name: filer
              containerPort: 8888
          readinessProbe:
            tcpSocket:
              port: s3
            periodSeconds: 5
          resources:
            requests: {cpu: "1", memory: 2Gi}
            limits: {memory: 4Gi}
          volumeMounts:
            - name: data
              mountPath: /home/weed/data
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: seaweedfs-data
---
apiVersion: v1
kind: Service
metadata:
  name: seaweedfs
spec:
  selector:
    app.kubernetes.io/name: seaweedfs
  ports:
    - name: s3
      port: 8333
      targetPort: s3
    - name: filer
      port: 8888
      targetPort: filer
